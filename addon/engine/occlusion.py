"""Stage 3: the geometry volume (blocking potential) and the transmittance of every cell face.

Blocking potential of a surface of area A and normal n in a cell of side h, for light crossing the
cell in direction w: B(w) = A |n.w| / h^2 (projected area over the cell's cross-section; Kaplanyan &
Dachsbacher 2010 use the same ratio). Every scene triangle counts, lit or not, and from both sides:
a wall blocks light whichever side it comes from (a one-sided lobe leaks through the back of every
single-sided plane, the classic LPV leak). |n.w| is even, so its band-1 SH is zero and band 0+1 would
make blocking isotropic (a floor would block light running along it as much as light falling on
it); we store band 0 and 2, which keeps the direction: sh.abs_cosine_sh.

The geometry volume lives on the light volume's cell corners (its cells are offset by half a cell):
blocking_sh has shape (6, nz + 1, ny + 1, nx + 1). A triangle is split into m x m congruent
sub-triangles with edges no longer than a quarter of a cell, and each adds its area to the corner cell that
holds its centroid. The face between two light-volume cells takes the mean of its 4 corners, and its
transmittance for a face flux is 1 - clamp(B(w), 0, 1), w the direction from the source cell's centre
to the target face (propagate.FACES.central_direction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import sh
from .gl import FixedPointSum, dispatch_size
from .grid import GEOMETRY_NUDGE, Grid, nudged_origin
from .propagate import DIRECTIONS, FACES

SUBDIVISION_EDGE = 0.25  # longest sub-triangle edge, in cells: area lands in its corner cell to 1/8 cell
MAX_SAMPLES = 1 << 31  # sample indices are 32-bit on the GPU
SAMPLE_CHUNK = 1 << 22  # geometry_volume_cpu: surface samples processed at once


@dataclass
class SampledTriangles:
    """Triangles that reach the geometry volume, with their subdivision counts."""

    vertices: np.ndarray  # (T, 3, 3) float64
    subdivisions: np.ndarray  # (T,) int64, m
    normal: np.ndarray  # (T, 3) unit
    area: np.ndarray  # (T,)

    @property
    def sample_count(self) -> int:
        return int((self.subdivisions**2).sum())


def _clip_polygon(poly: list[np.ndarray], axis: int, value: float, keep_above: bool) -> list[np.ndarray]:
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        da, db = a[axis] - value, b[axis] - value
        if not keep_above:
            da, db = -da, -db
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            out.append(a + (b - a) * (da / (da - db)))
    return out


def clip_polygon_to_box(poly: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """The vertices of the part of a convex polygon inside the box (Sutherland-Hodgman); [] if
    less than a triangle is left."""
    for axis in range(3):
        poly = _clip_polygon(poly, axis, lo[axis], True)
        if len(poly) < 3:
            return []
        poly = _clip_polygon(poly, axis, hi[axis], False)
        if len(poly) < 3:
            return []
    return poly


def clip_to_box(tri: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """Triangles covering the part of `tri` inside the box (clip_polygon_to_box, then a fan)."""
    poly = clip_polygon_to_box([tri[0], tri[1], tri[2]], lo, hi)
    return [np.array([poly[0], poly[k], poly[k + 1]]) for k in range(1, len(poly) - 1)]


def prepare_triangles(triangles: np.ndarray, grid: Grid, subdivision_edge: float = SUBDIVISION_EDGE) -> SampledTriangles:
    """Drop triangles outside the geometry volume and those without area; clip the few that are
    much larger than the volume so that no sample is wasted outside it; choose m per triangle
    (sub-triangle edges at most `subdivision_edge` cells)."""
    h = grid.cell_size
    lo = np.asarray(grid.origin) - 0.5 * h  # the corner cells reach half a cell past the grid
    hi = np.asarray(grid.upper) + 0.5 * h
    tris = triangles.astype(np.float64)
    inside = np.all(tris.max(axis=1) >= lo, axis=1) & np.all(tris.min(axis=1) <= hi, axis=1)
    tris = tris[inside]
    span = float(np.max(hi - lo))
    reach = np.max(tris.max(axis=1) - tris.min(axis=1), axis=1) if len(tris) else np.zeros(0)
    oversized = reach > 2.0 * span
    if oversized.any():
        clipped = [piece for tri in tris[oversized] for piece in clip_to_box(tri, lo, hi)]
        tris = np.concatenate([tris[~oversized], np.array(clipped).reshape(-1, 3, 3)])
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    keep = double_area > 0.0
    tris, cross, double_area = tris[keep], cross[keep], double_area[keep]
    edges = np.stack([tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 1], tris[:, 0] - tris[:, 2]], axis=1)
    longest = np.linalg.norm(edges, axis=2).max(axis=1)
    m = np.maximum(1, np.ceil(longest / (subdivision_edge * h))).astype(np.int64)
    if int((m * m).sum()) >= MAX_SAMPLES:
        raise ValueError(
            f"the geometry volume would need {int((m * m).sum()):,} surface samples (limit {MAX_SAMPLES:,}): "
            "use larger cells or tighter bounds"
        )
    return SampledTriangles(tris, m, cross / double_area[:, None], 0.5 * double_area)


def sub_triangle_barycentrics(q: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (u, v) along (v1 - v0, v2 - v0) of sub-triangle q of an m x m subdivision.
    Row i holds 2 (m - i) - 1 sub-triangles (alternately pointing up and down) and starts at
    q = i (2m - i); the GLSL in geometry_volume.vert computes the same."""
    q = q.astype(np.int64)
    m = m.astype(np.int64)
    i = np.floor(m - np.sqrt((m * m - q).astype(np.float64))).astype(np.int64)
    i = np.where((i + 1) * (2 * m - i - 1) <= q, i + 1, i)
    i = np.where(i * (2 * m - i) > q, i - 1, i)
    r = q - i * (2 * m - i)
    j = r // 2
    offset = np.where(r % 2 == 0, 1.0 / 3.0, 2.0 / 3.0)
    return (i + offset) / m, (j + offset) / m


def geometry_volume_cpu(prepared: SampledTriangles, grid: Grid) -> np.ndarray:
    nx, ny, nz = grid.dims
    corner_dims = np.array([nx + 1, ny + 1, nz + 1])
    n_corners = int(np.prod(corner_dims))
    out = np.zeros((6, n_corners))
    counts = prepared.subdivisions**2
    h = grid.cell_size
    origin = np.asarray(grid.origin)
    lobe = sh.abs_cosine_sh(prepared.normal) * (prepared.area / (counts * h * h))[:, None]  # (T, 6)
    for tri, p in sample_points(prepared, SAMPLE_CHUNK):
        corner = np.floor((p - origin) / h + 0.5 + GEOMETRY_NUDGE).astype(np.int64)  # ties: grid.BOUNDARY_NUDGE
        ok = np.all((corner >= 0) & (corner < corner_dims), axis=1)
        flat = corner[ok, 0] + corner_dims[0] * (corner[ok, 1] + corner_dims[1] * corner[ok, 2])
        w = lobe[tri[ok]]
        for k in range(6):
            out[k] += np.bincount(flat, weights=w[:, k], minlength=n_corners)
    return out.reshape(6, nz + 1, ny + 1, nx + 1).astype(np.float32)


def sample_points(prepared: SampledTriangles, chunk: int = SAMPLE_CHUNK):
    """The centroids of every triangle's m x m sub-triangles (each 1/m^2 of its area), in chunks
    of whole triangles of about `chunk` samples: yields (triangle index per sample, (S, 3) float64
    points)."""
    counts = prepared.subdivisions**2
    cum = np.cumsum(counts)
    start = 0
    while start < len(counts):
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + chunk, "right")), start + 1)
        tri = np.repeat(np.arange(start, stop), counts[start:stop])
        # Each sample's index within its triangle: its index in the chunk minus where its
        # triangle starts in the chunk (the chunk starts at sample `base`).
        q = np.arange(len(tri)) - np.repeat(cum[start:stop] - counts[start:stop] - base, counts[start:stop])
        u, v = sub_triangle_barycentrics(q, prepared.subdivisions[tri])
        verts = prepared.vertices[tri]
        yield tri, verts[:, 0] + u[:, None] * (verts[:, 1] - verts[:, 0]) + v[:, None] * (verts[:, 2] - verts[:, 0])
        start = stop


def face_transmittance_cpu(blocking_sh: np.ndarray) -> list[np.ndarray]:
    """Transmittance of the interior faces normal to x, y, z: (5, nz, ny, nx - 1), (5, nz, ny - 1,
    nx), (5, nz - 1, ny, nx), for the 5 target faces of the positive direction along that axis."""
    g = blocking_sh.astype(np.float64)
    faces = [
        0.25 * (g[:, :-1, :-1, 1:-1] + g[:, 1:, :-1, 1:-1] + g[:, :-1, 1:, 1:-1] + g[:, 1:, 1:, 1:-1]),
        0.25 * (g[:, :-1, 1:-1, :-1] + g[:, 1:, 1:-1, :-1] + g[:, :-1, 1:-1, 1:] + g[:, 1:, 1:-1, 1:]),
        0.25 * (g[:, 1:-1, :-1, :-1] + g[:, 1:-1, 1:, :-1] + g[:, 1:-1, :-1, 1:] + g[:, 1:-1, 1:, 1:]),
    ]
    out = []
    for axis, face_sh in enumerate(faces):
        d = DIRECTIONS.index((axis, +1))
        basis = sh.eval_band02(FACES.central_direction[d])  # (5, 6)
        blocking = np.tensordot(basis, face_sh, axes=([1], [0]))  # (5, ...)
        out.append((1.0 - np.clip(blocking, 0.0, 1.0)).astype(np.float32))
    return out


def axis_face_transmittance(prepared: SampledTriangles, grid: Grid) -> list[np.ndarray]:
    """Transport 'ordinates' (ordinates.py): the transmittance of the interior faces normal to x,
    y, z for light crossing them along that axis, each (1, nz, ny, nx - 1), (1, nz, ny - 1, nx),
    (1, nz - 1, ny, nx) (one entry: ordinates.SHARED_FACE).

    Light that crosses the face between two cells goes from one cell centre to the other, so what
    blocks it is the surface inside the face's own box: the face's square, h deep along the axis
    from one centre to the other. A surface of area A and normal n there covers A |n_a| / h^2 of
    the face seen along the axis a (its projection), exactly; T = 1 - clamp(sum, 0, 1). The
    geometry volume above stores the blocking per corner cell in SH bands 0 and 2, whose |n.w|
    is 0.19 instead of 0 at 90 degrees, and averages four corners on each face: a floor on a
    face plane then blocks 9% of the light crossing each face of the layer above it sideways (half
    of its corners lie on it), which measured -37% on every surface of cornell_open
    (python -m tools.accuracy.ordinates). Here a floor projects to a line on those faces and
    blocks none of it, and a wall on a face plane covers its faces whole: nothing passes it."""
    nx, ny, nz = grid.dims
    dims = (nx, ny, nz)
    h = grid.cell_size
    origin = np.asarray(nudged_origin(grid.origin, h, GEOMETRY_NUDGE))
    counts = prepared.subdivisions**2
    weight = prepared.area / (np.maximum(counts, 1) * h * h)  # a sample's share of its triangle, in face areas
    sums = [np.zeros(int(np.prod([d - 1 if a == axis else d for a, d in enumerate(dims)]))) for axis in range(3)]
    for tri, p in sample_points(prepared, SAMPLE_CHUNK):
        u = (p - origin) / h  # position in cells
        for axis in range(3):
            # The face box of face k along the axis spans cell centres k - 1/2 .. k + 1/2: k = round(u).
            along = np.floor(u[:, axis] + 0.5).astype(np.int64)
            index = [np.floor(u[:, a]).astype(np.int64) for a in range(3)]
            index[axis] = along - 1  # interior faces 1 .. n - 1 are entries 0 .. n - 2
            shape = [d - 1 if a == axis else d for a, d in enumerate(dims)]
            inside = np.all([(index[a] >= 0) & (index[a] < shape[a]) for a in range(3)], axis=0)
            flat = (index[2][inside] * shape[1] + index[1][inside]) * shape[0] + index[0][inside]
            covered = weight[tri[inside]] * np.abs(prepared.normal[tri[inside], axis])
            sums[axis] += np.bincount(flat, weights=covered, minlength=len(sums[axis]))
    out = []
    for axis in range(3):
        shape = [d - 1 if a == axis else d for a, d in enumerate(dims)]
        out.append((1.0 - np.clip(sums[axis], 0.0, 1.0)).astype(np.float32).reshape(1, shape[2], shape[1], shape[0]))
    return out


# --- GPU ------------------------------------------------------------------------------------------


def geometry_volume_gpu(gpu, prepared: SampledTriangles, grid: Grid):
    """One invocation per sub-triangle adds its blocking SH to its corner cell with exact
    fixed-point sums (gl.FixedPointSum). Returns a planar float32 SSBO laid out like blocking_sh."""
    ctx = gpu.ctx
    nx, ny, nz = grid.dims
    cdims = (nx + 1, ny + 1, nz + 1)
    corners = int(np.prod(cdims))
    total = prepared.sample_count
    counts = prepared.subdivisions**2
    h = grid.cell_size
    weight = prepared.area / (np.maximum(counts, 1) * h * h)
    coeffs = np.zeros((len(counts), 8), dtype=np.float32)  # 6 coefficients, padded to 2 vec4s
    coeffs[:, :6] = sh.abs_cosine_sh(prepared.normal) * weight[:, None]
    bound = float(np.abs(coeffs).max()) if len(coeffs) else 0.0
    sums = FixedPointSum(gpu, coefficients=6, slots=corners, bound=bound, contributions=total)
    if total:
        tri_data = np.zeros((len(counts), 12), dtype=np.float32)  # v0, v1 - v0, v2 - v0 as vec4s
        tri_data[:, 0:3] = prepared.vertices[:, 0]
        tri_data[:, 4:7] = prepared.vertices[:, 1] - prepared.vertices[:, 0]
        tri_data[:, 8:11] = prepared.vertices[:, 2] - prepared.vertices[:, 0]
        first = (np.cumsum(counts) - counts).astype(np.uint32)
        inputs = [
            ctx.buffer(tri_data.tobytes()),
            ctx.buffer(coeffs.tobytes()),
            ctx.buffer(first.tobytes()),
            ctx.buffer(prepared.subdivisions.astype(np.uint32).tobytes()),
        ]
        prog = gpu.compute("geometry_volume.comp")
        prog["triangle_count"].value = len(counts)
        prog["sample_count"].value = total
        prog["grid_origin"].value = nudged_origin(grid.origin, h, GEOMETRY_NUDGE)
        prog["cell_size"].value = h
        prog["corner_dims"].value = cdims
        sums.bind(prog)
        for binding, buf in enumerate(inputs, start=1):
            buf.bind_to_storage_buffer(binding)
        groups = -(-total // 64)
        for first_group in range(0, groups, 65535):  # work-group counts are limited to 65535
            prog["first_group"].value = first_group
            prog.run(min(65535, groups - first_group))
        ctx.memory_barrier()
        for buf in inputs:
            buf.release()
    out = sums.resolve(values_per_coefficient=corners)
    ctx.finish()
    sums.release()
    return out


def face_transmittance_gpu(gpu, blocking_buffer, grid: Grid) -> list:
    """The three interior-face transmittance buffers (layout of face_transmittance_cpu)."""
    ctx = gpu.ctx
    nx, ny, nz = grid.dims
    prog = gpu.compute("face_transmittance.comp")
    prog["grid_dims"].value = grid.dims
    out = []
    for axis in range(3):
        face_dims = [nx, ny, nz]
        face_dims[axis] -= 1
        count = int(np.prod(face_dims))
        buf = ctx.buffer(reserve=max(5 * 4 * count, 16))
        if count:
            d = DIRECTIONS.index((axis, +1))
            prog["axis"].value = axis
            prog["face_basis"].write(sh.eval_band02(FACES.central_direction[d]).astype(np.float32).tobytes())
            blocking_buffer.bind_to_storage_buffer(0)
            buf.bind_to_storage_buffer(1)
            prog.run(*dispatch_size(face_dims))
        out.append(buf)
    ctx.finish()
    return out


# --- memory ---------------------------------------------------------------------------------------


def sample_count_bound(triangles: np.ndarray, grid: Grid, spacing_cells: float = SUBDIVISION_EDGE) -> int:
    """Surface samples of the scene's triangles subdivided as prepare_triangles does (m = ceil(
    longest edge / (spacing_cells h)) per triangle, m^2 samples; bounce.surface_samples passes its
    own spacing), without the culling to the volume (an upper bound).
    Triangles far larger than the volume are clipped to it there, so an edge counts at most the
    volume's diagonal. Computed in float32 chunks: a few MB at most."""
    h = grid.cell_size
    diagonal = math.sqrt(sum(((n + 1) * h) ** 2 for n in grid.dims))
    total = 0
    for start in range(0, len(triangles), 1 << 18):
        t = triangles[start : start + (1 << 18)]
        longest = np.zeros(len(t), dtype=np.float32)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            np.maximum(longest, np.linalg.norm(t[:, b] - t[:, a], axis=1), out=longest)
        m = np.maximum(1.0, np.ceil(np.minimum(longest.astype(np.float64), diagonal) / (spacing_cells * h)))
        total += int((m * m).sum())
    return total


def memory_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict[str, int]:
    """Bytes per buffer the geometry volume and the face transmittance allocate (memory.py sums the
    stages): none without occlusion. With T triangles, C cells, K = (nx+1)(ny+1)(nz+1) corners and
    S surface samples (sample_count_bound)."""
    if not bool(settings.occlusion):
        return {}
    T = int(len(scene.triangles))
    nx, ny, nz = grid.dims
    C = nx * ny * nz
    K = (nx + 1) * (ny + 1) * (nz + 1)
    cpu = backend == "cpu"
    out: dict[str, int] = {}
    if backend == "gpu":
        # geometry_volume_gpu's fixed-point sums, 64-bit, 6 coefficients per corner: one term with
        # injection's (memory.py adds the two).
        out["fixed_point_counters"] = 8 * 6 * K
    # prepare_triangles: float64 vertices, edges, normals and areas: ~300 B per triangle;
    # geometry_volume_cpu: the corner sums (float64 6 per corner), and per sample in a chunk (at
    # most SAMPLE_CHUNK) the vertices (float64 3 x 3), barycentrics, point, corner index, weights:
    # ~300 B. On the GPU: the float32 volume (24 B per corner) and the triangles' vertex buffer
    # (12 floats, 48 B per triangle).
    # face_transmittance_cpu: the corner volume in float64 (48 B per corner), the three face
    # averages (float64 6 per face, ~3 C faces) and the blocking and clip temporaries (float64
    # 5 x 2 per face).
    out["geometry_triangle_setup"] = 300 * T
    out["geometry_volume"] = (24 + 48) * K if cpu else 24 * K
    out["geometry_sample_temporaries"] = 300 * min(sample_count_bound(scene.triangles, grid, SUBDIVISION_EDGE), SAMPLE_CHUNK) if cpu else 48 * T
    out["face_transmittance"] = 3 * 5 * 4 * C  # float32, 5 target faces per interior face
    out["face_transmittance_temporaries"] = (48 * K + 144 * C + 80 * C) if cpu else 0
    return out

"""Stage 1: the reflective shadow map (RSM).

An orthographic view along the sun's travel direction that covers the light volume. Every texel
stores the world position, the normal (turned to face the sun: surfaces reflect from the side the
light hits, as in Cycles) and the reflected flux of the first surface the sun hits there:
    Phi = albedo * E_sun * t^2      (watts; t^2 is the texel's footprint perpendicular to the sun,
                                     so there is no extra cosine: docs/physics.md)

Both implementations rasterise the same triangles with the same rules, so that they agree texel
for texel: vertex positions are snapped to 1/256 of a texel here, before either sees them (the GPU's
own fixed-point snap then changes nothing), texel centres are sampled, and an edge through a texel
centre covers it only if it is a left edge or a bottom edge (GL window coordinates, y up; Mesa's
rule, checked by tests/test_rsm.py against the GPU). Ties in depth go to the triangle drawn first
(GL_LESS), i.e. the lowest index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .grid import Grid
from .scene import SceneData, Sun

SUBPIXEL = 256  # fixed-point steps per texel (8 bits, what GL rasterisers commonly use)


@dataclass(frozen=True)
class RsmView:
    """Orthographic sun view: texel (i, j) centre = corner + (i + 0.5) t right + (j + 0.5) t up."""

    right: np.ndarray  # (3,) unit
    up: np.ndarray  # (3,) unit
    forward: np.ndarray  # (3,) unit, the sun's travel direction
    corner_uv: tuple[float, float]  # (u, v) of the map's lower-left corner
    depth_range: tuple[float, float]  # along forward, the nearest and farthest scene point
    size: int
    texel_size: float


@dataclass
class Rsm:
    """position, normal, flux: (size, size, 3) float32 indexed [row j (up), column i (right)].
    covered: (size, size) bool, a surface is seen there (its albedo may still be zero)."""

    position: np.ndarray
    normal: np.ndarray
    flux: np.ndarray
    covered: np.ndarray
    view: RsmView
    triangle: Optional[np.ndarray] = None  # (size, size) int64 scene triangle seen, -1: none (CPU only)


@dataclass
class RsmTriangles:
    """The triangles as both rasterisers see them (degenerate ones dropped)."""

    window_fixed: np.ndarray  # (T, 3, 2) int64, window coordinates in 1/SUBPIXEL texels
    depth: np.ndarray  # (T, 3) float64 in [0, 1], 0 nearest the sun
    world: np.ndarray  # (T, 3, 3) float32
    normal: np.ndarray  # (T, 3) float32, unit, facing the sun
    flux: np.ndarray  # (T, 3) float32, watts per texel
    source: np.ndarray  # (T,) int64, each kept triangle's index in the scene

    @property
    def window(self) -> np.ndarray:
        return self.window_fixed.astype(np.float64) / SUBPIXEL


def sun_basis(direction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    forward = np.asarray(direction, dtype=np.float64)
    forward = forward / np.linalg.norm(forward)
    # The helper axis is the world axis least aligned with the sun, so the basis never degenerates.
    helper = np.zeros(3)
    helper[int(np.argmin(np.abs(forward)))] = 1.0
    right = np.cross(forward, helper)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return right, up, forward


def make_view(grid: Grid, scene: SceneData, sun: Sun, size: int) -> RsmView:
    """The square map that covers the grid's box as seen from the sun, at square texels; its depth
    range spans the whole scene so that occluders outside the box still cast shadows into it."""
    right, up, forward = sun_basis(sun.direction)
    corners = grid.corners()
    u, v = corners @ right, corners @ up
    side = max(float(u.max() - u.min()), float(v.max() - v.min()), 1e-12)
    cu, cv = 0.5 * (u.max() + u.min()), 0.5 * (v.max() + v.min())
    pts = np.concatenate([scene.triangles.reshape(-1, 3).astype(np.float64), corners])
    depth = pts @ forward
    span = float(depth.max() - depth.min())
    pad = 1e-3 * span + 1e-6  # keeps the nearest and farthest points off the clip planes
    return RsmView(
        right=right,
        up=up,
        forward=forward,
        corner_uv=(float(cu - 0.5 * side), float(cv - 0.5 * side)),
        depth_range=(float(depth.min() - pad), float(depth.max() + pad)),
        size=int(size),
        texel_size=side / size,
    )


def prepare_triangles(scene: SceneData, sun: Sun, view: RsmView) -> RsmTriangles:
    tris = scene.triangles.astype(np.float64)
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    cross = np.cross(e1, e2)
    length = np.linalg.norm(cross, axis=1)
    u = (tris @ view.right - view.corner_uv[0]) / view.texel_size
    v = (tris @ view.up - view.corner_uv[1]) / view.texel_size
    fixed = np.stack([np.round(u * SUBPIXEL), np.round(v * SUBPIXEL)], axis=-1)
    # Drop triangles with no area, and those edge-on to the sun or outside the map (no texel can
    # see them); clamp the rest to a range whose products stay exact in int64.
    fixed_area = (fixed[:, 1, 0] - fixed[:, 0, 0]) * (fixed[:, 2, 1] - fixed[:, 0, 1]) - (
        fixed[:, 2, 0] - fixed[:, 0, 0]
    ) * (fixed[:, 1, 1] - fixed[:, 0, 1])
    limit = float(view.size * SUBPIXEL)
    on_map = (
        (fixed[..., 0].max(axis=1) >= 0)
        & (fixed[..., 0].min(axis=1) <= limit)
        & (fixed[..., 1].max(axis=1) >= 0)
        & (fixed[..., 1].min(axis=1) <= limit)
    )
    keep = (length > 0.0) & (fixed_area != 0.0) & on_map
    # Edge functions multiply two coordinate differences: |coordinate| < 2^29 keeps them exact in
    # int64. That is 2M texels off the map; only a triangle reaching farther is bent by the clamp.
    big = float(1 << 29)
    fixed = np.clip(fixed[keep], -big, big).astype(np.int64)
    normal = cross[keep] / length[keep, None]
    facing_away = (normal @ view.forward) > 0.0
    normal[facing_away] *= -1.0
    d0, d1 = view.depth_range
    depth = (tris[keep] @ view.forward - d0) / (d1 - d0)
    irradiance = np.asarray(sun.irradiance, dtype=np.float64)
    flux = scene.albedo[keep].astype(np.float64) * irradiance * view.texel_size**2
    return RsmTriangles(
        window_fixed=fixed,
        depth=depth,
        world=scene.triangles[keep],
        normal=normal.astype(np.float32),
        flux=flux.astype(np.float32),
        source=np.flatnonzero(keep),
    )


def map_corner_world(view: RsmView) -> np.ndarray:
    """The world point at the map's lower-left corner, at depth 0 along the sun."""
    return view.corner_uv[0] * view.right + view.corner_uv[1] * view.up


def texel_world_positions(view: RsmView, i, j, plane_point, plane_normal) -> np.ndarray:
    """World position seen at texel centre (i, j): the sun ray through the centre meets the
    triangle's plane. Both backends compute it this way (rsm.frag too) rather than interpolating
    vertex positions, so that they agree to float32 rounding on the same plane equation."""
    t = view.texel_size
    lateral = (
        map_corner_world(view)
        + ((np.asarray(i) + 0.5) * t)[:, None] * view.right
        + ((np.asarray(j) + 0.5) * t)[:, None] * view.up
    )
    n = plane_normal.astype(np.float64)
    along = np.einsum("ij,ij->i", n, plane_point.astype(np.float64) - lateral) / (n @ view.forward)
    return lateral + along[:, None] * view.forward


# --- CPU: vectorised rasteriser ------------------------------------------------------------------

_PIXELS_PER_CHUNK = 1 << 22


def _edge_inclusion(x0, y0, x1, y1) -> np.ndarray:
    """For counter-clockwise edges: a left edge (going down) or a bottom edge (going right)
    covers the texel centres that lie exactly on it."""
    dx, dy = x1 - x0, y1 - y0
    return (dy < 0) | ((dy == 0) & (dx > 0))


def render_rsm_cpu(tris: RsmTriangles, view: RsmView) -> Rsm:
    size = view.size
    n_pix = size * size
    best_depth = np.full(n_pix, np.inf)
    best_tri = np.full(n_pix, -1, dtype=np.int64)

    X = tris.window_fixed[..., 0].copy()
    Y = tris.window_fixed[..., 1].copy()
    # Counter-clockwise order for every triangle (the inclusion rule is stated for it).
    area = (X[:, 1] - X[:, 0]) * (Y[:, 2] - Y[:, 0]) - (X[:, 2] - X[:, 0]) * (Y[:, 1] - Y[:, 0])
    flip = area < 0
    X[flip, 1], X[flip, 2] = X[flip, 2].copy(), X[flip, 1].copy()
    Y[flip, 1], Y[flip, 2] = Y[flip, 2].copy(), Y[flip, 1].copy()
    Z = tris.depth.copy()
    Z[flip, 1], Z[flip, 2] = Z[flip, 2].copy(), Z[flip, 1].copy()
    area = np.abs(area)

    half = SUBPIXEL // 2
    # Texel centres inside each triangle's box: centre of texel i is i * SUBPIXEL + half.
    i_lo = np.clip(-((half - X.min(axis=1)) // SUBPIXEL), 0, size)  # ceil((xmin - half) / S)
    i_hi = np.clip((X.max(axis=1) - half) // SUBPIXEL, -1, size - 1)
    j_lo = np.clip(-((half - Y.min(axis=1)) // SUBPIXEL), 0, size)
    j_hi = np.clip((Y.max(axis=1) - half) // SUBPIXEL, -1, size - 1)
    width = np.maximum(i_hi - i_lo + 1, 0)
    height = np.maximum(j_hi - j_lo + 1, 0)

    # Split tall boxes into bands of rows so that no chunk exceeds the pixel budget.
    rows_per_band = np.maximum(_PIXELS_PER_CHUNK // np.maximum(width, 1), 1)
    bands_per_tri = np.where(width > 0, -(-height // rows_per_band), 0)
    band_tri = np.repeat(np.arange(len(X)), bands_per_tri)
    band_first = np.cumsum(bands_per_tri) - bands_per_tri
    band_k = np.arange(len(band_tri)) - np.repeat(band_first, bands_per_tri)
    band_j0 = j_lo[band_tri] + band_k * rows_per_band[band_tri]
    band_rows = np.minimum(rows_per_band[band_tri], j_hi[band_tri] + 1 - band_j0)
    band_pixels = band_rows * width[band_tri]

    edges = [(0, 1), (1, 2), (2, 0)]
    include = [_edge_inclusion(X[:, a], Y[:, a], X[:, b], Y[:, b]) for a, b in edges]

    cum = np.cumsum(band_pixels)
    start = 0
    while start < len(band_tri):
        stop = int(np.searchsorted(cum, (cum[start - 1] if start else 0) + _PIXELS_PER_CHUNK, "right"))
        stop = max(stop, start + 1)
        b = np.arange(start, stop)
        counts = band_pixels[b]
        total = int(counts.sum())
        start = stop
        if total == 0:
            continue
        owner = np.repeat(b, counts)
        local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        t = band_tri[owner]
        w = width[t]
        px = i_lo[t] + local % w
        py = band_j0[owner] + local // w
        cx = px * SUBPIXEL + half
        cy = py * SUBPIXEL + half
        inside = np.ones(total, dtype=bool)
        e_val = []
        for (a, bb), inc in zip(edges, include):
            e = (X[t, bb] - X[t, a]) * (cy - Y[t, a]) - (Y[t, bb] - Y[t, a]) * (cx - X[t, a])
            inside &= (e > 0) | ((e == 0) & inc[t])
            e_val.append(e)
        if not inside.any():
            continue
        t, px, py = t[inside], px[inside], py[inside]
        # Depth only decides visibility. e_val[k] is opposite vertex (k + 2) % 3: edge 0-1 weighs
        # vertex 2, edge 1-2 vertex 0.
        w2 = e_val[0][inside] / area[t]
        w0 = e_val[1][inside] / area[t]
        depth = w0 * Z[t, 0] + (1.0 - w0 - w2) * Z[t, 1] + w2 * Z[t, 2]
        pix = py * size + px
        order = np.lexsort((t, depth, pix))
        pix, depth, t = pix[order], depth[order], t[order]
        first = np.ones(len(pix), dtype=bool)
        first[1:] = pix[1:] != pix[:-1]
        pix, depth, t = pix[first], depth[first], t[first]
        wins = (depth < best_depth[pix]) | ((depth == best_depth[pix]) & (t < best_tri[pix]))
        pix = pix[wins]
        best_depth[pix] = depth[wins]
        best_tri[pix] = t[wins]

    covered = best_tri >= 0
    tri = best_tri[covered]
    texel = np.flatnonzero(covered)
    pos = texel_world_positions(view, texel % size, texel // size, tris.world[tri, 0], tris.normal[tri])

    position = np.zeros((n_pix, 3), dtype=np.float32)
    normal = np.zeros((n_pix, 3), dtype=np.float32)
    flux = np.zeros((n_pix, 3), dtype=np.float32)
    position[covered] = pos
    normal[covered] = tris.normal[tri]
    flux[covered] = tris.flux[tri]
    shape = (size, size)
    return Rsm(
        position=position.reshape(shape + (3,)),
        normal=normal.reshape(shape + (3,)),
        flux=flux.reshape(shape + (3,)),
        covered=covered.reshape(shape),
        view=view,
        triangle=(np.where(covered, tris.source[np.maximum(best_tri, 0)], -1) if len(tris.source) else best_tri).reshape(shape),
    )


# --- GPU: hardware rasteriser ---------------------------------------------------------------------


def viewport_size(size: int) -> int:
    """A power-of-two viewport at least as large as the map: window coordinates in 1/256 texel
    steps then survive the trip through normalised device coordinates exactly in float32."""
    return 1 << max(0, math.ceil(math.log2(size)))


class RsmGpu:
    """An RSM held on the GPU as three RGBA32F textures (position + coverage, normal, flux), the
    form injection reads; `read()` brings it back as an Rsm."""

    def __init__(self, gpu, view: RsmView, max_texel_flux: float):
        size = view.size
        self.view = view
        self.size = size
        self.max_texel_flux = float(max_texel_flux)  # bounds the injection's fixed-point sums
        self.position = gpu.ctx.texture((size, size), 4, dtype="f4")
        self.normal = gpu.ctx.texture((size, size), 4, dtype="f4")
        self.flux = gpu.ctx.texture((size, size), 4, dtype="f4")

    @classmethod
    def upload(cls, gpu, rsm: Rsm) -> "RsmGpu":
        out = cls(gpu, rsm.view, float(rsm.flux.max(initial=0.0)))

        def rgba(rgb, w):
            return np.ascontiguousarray(np.concatenate([rgb, w[..., None]], axis=-1), dtype=np.float32).tobytes()

        zero = np.zeros(rsm.covered.shape, dtype=np.float32)
        out.position.write(rgba(rsm.position, rsm.covered.astype(np.float32)))
        out.normal.write(rgba(rsm.normal, zero))
        out.flux.write(rgba(rsm.flux, zero))
        return out

    def read(self) -> Rsm:
        def grab(tex):
            return np.frombuffer(tex.read(), dtype=np.float32).reshape(self.size, self.size, 4)

        pos, nrm, flx = grab(self.position), grab(self.normal), grab(self.flux)
        return Rsm(
            position=pos[..., :3].copy(),
            normal=nrm[..., :3].copy(),
            flux=flx[..., :3].copy(),
            covered=pos[..., 3] > 0.5,
            view=self.view,
        )

    def release(self) -> None:
        for tex in (self.position, self.normal, self.flux):
            tex.release()


def render_rsm_gpu(gpu, tris: RsmTriangles, view: RsmView) -> RsmGpu:
    ctx, mgl = gpu.ctx, gpu.moderngl
    out = RsmGpu(gpu, view, float(tris.flux.max(initial=0.0)))
    depth = ctx.depth_texture((view.size, view.size))
    fbo = ctx.framebuffer(color_attachments=[out.position, out.normal, out.flux], depth_attachment=depth)
    fbo.use()
    side = viewport_size(view.size)
    fbo.viewport = (0, 0, side, side)
    ctx.disable(mgl.CULL_FACE | mgl.BLEND)
    ctx.enable(mgl.DEPTH_TEST)
    ctx.depth_func = "<"
    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
    n = len(tris.world)
    if n:
        ndc = (tris.window_fixed.astype(np.float64) / SUBPIXEL * (2.0 / side) - 1.0).astype(np.float32)
        vertices = np.concatenate(
            [
                ndc,
                (tris.depth * 2.0 - 1.0).astype(np.float32)[..., None],
                np.repeat(tris.world[:, :1], 3, axis=1),
                np.repeat(tris.normal[:, None], 3, axis=1),
                np.repeat(tris.flux[:, None], 3, axis=1),
            ],
            axis=2,
        )
        vbo = ctx.buffer(np.ascontiguousarray(vertices, dtype=np.float32).tobytes())
        prog = gpu.program("rsm.vert", "rsm.frag")
        vao = ctx.vertex_array(
            prog, [(vbo, "2f 1f 3f 3f 3f", "in_ndc", "in_depth", "in_plane_point", "in_normal", "in_flux")]
        )
        prog["map_corner"].value = tuple(map_corner_world(view))
        prog["texel_right"].value = tuple(view.right * view.texel_size)
        prog["texel_up"].value = tuple(view.up * view.texel_size)
        prog["sun_forward"].value = tuple(view.forward)
        vao.render(mgl.TRIANGLES)
        vao.release()
        vbo.release()
    ctx.disable(mgl.DEPTH_TEST)
    ctx.finish()
    fbo.release()
    depth.release()
    return out


# --- memory ---------------------------------------------------------------------------------------


def memory_bytes(grid: Grid, settings, scene: SceneData, backend: str = "cpu") -> dict[str, int]:
    """Bytes per buffer the shadow maps allocate (memory.py sums the stages), with P = rsm_size^2
    texels per sun and T triangles. The grid does not enter."""
    P = int(settings.rsm_size) ** 2
    suns = len(scene.suns)
    T = int(len(scene.triangles))
    out: dict[str, int] = {}
    # prepare_triangles, per sun: float64 copies of the triangles (72 B), edges, cross product,
    # u, v, snapped coordinates and their clip (~8 arrays of 24-48 B), normals, depth, flux: ~500 B
    # per triangle at its peak; the RsmTriangles it returns (int64 window 48, float64 depth 24,
    # float32 world 36, normal 12, flux 12) are 132 B per triangle.
    out["rsm_triangle_setup"] = 500 * T
    # RSM outputs, every sun's kept until injection: position, normal, flux (float32 x 3 each) and
    # covered (bool) = 37 B per texel. On the GPU: three RGBA32F textures and a 32-bit depth = 52 B.
    out["rsm_textures"] = suns * P * (52 if backend == "gpu" else 37)
    if backend == "gpu":
        # render_rsm_gpu's vertex buffer: 3 vertices x 12 floats per triangle.
        out["rsm_vertex_buffer"] = 144 * T
    else:
        # render_rsm_cpu: best depth (float64) and triangle (int64) per texel, 16 B; a chunk of
        # candidate texels (at most _PIXELS_PER_CHUNK; a triangle's box holds about twice its
        # texels, so about 2 P for a scene of depth complexity 1) holds ~20 int64/float64 arrays at
        # once (owner, local, t, w, px, py, cx, cy, three edge values, their temporaries, the
        # winners' depth, weights, sort order): ~160 B per candidate (measured peak: 150); the world
        # positions of the covered texels (float64 (P, 3) and two temporaries of that size) are
        # 72 B per texel.
        chunk = min(_PIXELS_PER_CHUNK, 2 * P)
        out["rsm_raster_temporaries"] = 16 * P + 160 * chunk + 72 * P
    return out

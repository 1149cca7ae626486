"""A small numpy ray caster for the sample scenes: what the camera sees, the direct sun on it, and
diffuse shading with an indirect term from the light volume. Vectorised over rays x triangles in
chunks (no per-pixel Python), so a 320 x 240 image of a few hundred triangles takes about a second.

Shading is Lambertian, in the engine's units (docs/physics.md): irradiance E in W/m^2, outgoing radiance
L = albedo * E / pi in W/(m^2 sr).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")  # files only: no display on the machines that run the main job
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from addon.engine import SceneData  # noqa: E402
from sample_scenes.procedural import Camera  # noqa: E402

# Rays x triangles per chunk: about eight float64 arrays of this many elements are alive at once,
# so 2^21 bounds the working memory near 130 MB.
PAIRS_PER_CHUNK = 1 << 21
# How far shadow rays start off the surface (metres): clears float error, far below any feature.
SHADOW_RAY_OFFSET = 1e-3
LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709, linear RGB


@dataclass
class SurfaceHits:
    """What each pixel sees; arrays are (height, width, ...) and zero where `hit` is False.
    `normal` is the unit geometric normal turned towards the camera."""

    hit: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    triangle: np.ndarray  # index into the scene's triangles, -1 where nothing is hit


class _TriangleTerms:
    """Moller-Trumbore, with its ray x triangle dot products regrouped as matrix products.

    For a ray O + tD and a triangle v0, e1 = v1 - v0, e2 = v2 - v0, Moller-Trumbore computes
        det = e1 . (D x e2),  u = (O - v0) . (D x e2) / det,
        v = D . ((O - v0) x e1) / det,  t = e2 . ((O - v0) x e1) / det.
    Expanding the triple products separates what depends on the ray from what depends on the
    triangle (with W = O x D):
        det    = D . (e2 x e1)
        u det  = W . e2 - D . (e2 x v0)
        v det  = -W . e1 - D . (v0 x e1)
        t det  = O . (e1 x e2) - e2 . (v0 x e1)
    so a chunk of rays against all triangles is a handful of (R, 3) @ (3, T) products instead of
    (R, T, 3) cross products."""

    def __init__(self, triangles: np.ndarray) -> None:
        tris = np.asarray(triangles, dtype=np.float64)
        v0 = tris[:, 0]
        self.e1 = tris[:, 1] - v0
        self.e2 = tris[:, 2] - v0
        self.det_term = np.cross(self.e2, self.e1)
        self.u_term = np.cross(self.e2, v0)
        self.v_term = np.cross(v0, self.e1)
        self.normal_term = np.cross(self.e1, self.e2)
        self.t_offset = np.einsum("ij,ij->i", self.e2, self.v_term)
        # A ray counts as parallel to a triangle when |det| is this small against |e1| |e2|.
        self.parallel_limit = 1e-12 * np.linalg.norm(self.e1, axis=1) * np.linalg.norm(self.e2, axis=1)
        self.count = len(tris)

    def distances(self, origins: np.ndarray, directions: np.ndarray, t_min: float) -> np.ndarray:
        """(R, T) ray parameter of every hit with t > t_min, inf where the ray misses."""
        w = np.cross(origins, directions)
        det = directions @ self.det_term.T
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_det = 1.0 / det
            u = (w @ self.e2.T - directions @ self.u_term.T) * inv_det
            v = (-(w @ self.e1.T) - directions @ self.v_term.T) * inv_det
            t = (origins @ self.normal_term.T - self.t_offset) * inv_det
        inside = (np.abs(det) > self.parallel_limit) & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > t_min)
        return np.where(inside, t, np.inf)


def _ray_chunks(ray_count: int, triangle_count: int):
    step = max(1, PAIRS_PER_CHUNK // max(triangle_count, 1))
    for start in range(0, ray_count, step):
        yield slice(start, min(start + step, ray_count))


def nearest_hits(terms: _TriangleTerms, origins, directions, t_min: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Distance and triangle index of each ray's nearest hit (inf and -1 where it misses)."""
    distance = np.full(len(origins), np.inf)
    triangle = np.full(len(origins), -1, dtype=np.int64)
    for chunk in _ray_chunks(len(origins), terms.count):
        t = terms.distances(origins[chunk], directions[chunk], t_min)
        best = np.argmin(t, axis=1)
        best_t = t[np.arange(len(best)), best]
        found = np.isfinite(best_t)
        distance[chunk] = best_t
        triangle[chunk] = np.where(found, best, -1)
    return distance, triangle


def any_hits(terms: _TriangleTerms, origins, directions, t_min: float = 0.0) -> np.ndarray:
    """Whether each ray hits anything at all (shadow rays towards a sun at infinity)."""
    blocked = np.zeros(len(origins), dtype=bool)
    for chunk in _ray_chunks(len(origins), terms.count):
        blocked[chunk] = np.isfinite(terms.distances(origins[chunk], directions[chunk], t_min)).any(axis=1)
    return blocked


def camera_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions, (height * width, 3), row by row from the top-left pixel."""
    position = np.asarray(camera.position, dtype=np.float64)
    forward = np.asarray(camera.target, dtype=np.float64) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(camera.up, dtype=np.float64))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    half_height = math.tan(math.radians(camera.fov_deg) / 2)
    half_width = half_height * camera.width / camera.height
    x = ((np.arange(camera.width) + 0.5) / camera.width * 2 - 1) * half_width
    y = (1 - (np.arange(camera.height) + 0.5) / camera.height * 2) * half_height
    xx, yy = np.meshgrid(x, y)  # (height, width)
    directions = forward + xx.reshape(-1, 1) * right + yy.reshape(-1, 1) * up
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return np.broadcast_to(position, directions.shape), directions


def trace_camera(scene: SceneData, camera: Camera) -> SurfaceHits:
    terms = _TriangleTerms(scene.triangles)
    origins, directions = camera_rays(camera)
    distance, triangle = nearest_hits(terms, origins, directions)
    hit = triangle >= 0
    pixels = camera.height * camera.width
    position = np.zeros((pixels, 3))
    normal = np.zeros((pixels, 3))
    albedo = np.zeros((pixels, 3))
    position[hit] = origins[hit] + distance[hit, None] * directions[hit]
    face = terms.normal_term[triangle[hit]]
    face /= np.linalg.norm(face, axis=1, keepdims=True)
    towards_camera = np.einsum("ij,ij->i", face, directions[hit]) > 0.0
    face[towards_camera] *= -1.0
    normal[hit] = face
    albedo[hit] = scene.albedo[triangle[hit]]
    shape = (camera.height, camera.width)
    return SurfaceHits(
        hit=hit.reshape(shape),
        position=position.reshape(shape + (3,)),
        normal=normal.reshape(shape + (3,)),
        albedo=albedo.reshape(shape + (3,)),
        triangle=triangle.reshape(shape),
    )


def direct_irradiance(scene: SceneData, hits: SurfaceHits) -> np.ndarray:
    """Sun irradiance (W/m^2, (height, width, 3)) on the visible surfaces, summed over the suns:
    E = irradiance * max(0, n . -direction) where a shadow ray towards the sun escapes."""
    terms = _TriangleTerms(scene.triangles)
    position, normal = hits.position[hits.hit], hits.normal[hits.hit]
    irradiance = np.zeros(position.shape)
    for sun in scene.suns:
        towards_sun = -np.asarray(sun.direction)
        cosine = normal @ towards_sun
        facing = cosine > 0.0  # only these can be lit: trace shadow rays for them alone
        origins = position[facing] + SHADOW_RAY_OFFSET * normal[facing]
        lit = np.zeros(len(position), dtype=bool)
        lit[facing] = ~any_hits(terms, origins, np.broadcast_to(towards_sun, origins.shape))
        irradiance += np.where(lit, cosine, 0.0)[:, None] * np.asarray(sun.irradiance)
    out = np.zeros(hits.position.shape)
    out[hits.hit] = irradiance
    return out


def shade(albedo: np.ndarray, direct: np.ndarray, indirect: np.ndarray | float = 0.0) -> np.ndarray:
    """Outgoing radiance of a Lambertian surface: albedo * (E_direct + E_indirect) / pi."""
    return albedo * (direct + indirect) / math.pi


def luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb @ LUMINANCE_WEIGHTS


def exposure_for(radiance: np.ndarray, mask: np.ndarray, percentile: float = 99.0) -> float:
    """The exposure that maps the given percentile of the surface pixels' luminance to white."""
    level = float(np.percentile(luminance(radiance[mask]), percentile)) if mask.any() else 0.0
    return 1.0 / level if level > 0.0 else 1.0


def tone_map(radiance: np.ndarray, exposure: float) -> np.ndarray:
    """Linear radiance -> display sRGB in [0, 1]: scale by exposure, clip, apply the sRGB curve."""
    linear = np.clip(radiance * exposure, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)


def write_png(path, image: np.ndarray) -> None:
    """An (height, width, 3) image in [0, 1]."""
    plt.imsave(path, np.clip(image, 0.0, 1.0))


def write_false_colour_png(path, values: np.ndarray, mask: np.ndarray, label: str, title: str) -> None:
    """A scalar image in a perceptual colour map with a labelled colour bar; pixels outside
    `mask` are left black. The scale tops out at the 99th percentile so a few hot pixels do not
    wash the rest out."""
    height, width = values.shape
    shown = np.ma.masked_array(values, mask=~mask)
    top = float(np.percentile(values[mask], 99.0)) if mask.any() else 1.0
    colour_map = plt.get_cmap("inferno").with_extremes(bad="black")
    dpi = 100
    figure, axes = plt.subplots(figsize=(1.3 * width / dpi, 1.1 * height / dpi), dpi=dpi)
    picture = axes.imshow(shown, cmap=colour_map, vmin=0.0, vmax=top if top > 0.0 else 1.0)
    axes.set_axis_off()
    axes.set_title(title, fontsize=8)
    colour_bar = figure.colorbar(picture, ax=axes, fraction=0.05, pad=0.02)
    colour_bar.set_label(label, fontsize=7)
    colour_bar.ax.tick_params(labelsize=6)
    figure.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(figure)

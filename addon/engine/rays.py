"""Rays against the scene's real triangles on the CPU: Intel Embree through the `embreex` package
(the ray engine Cycles itself uses on the CPU). The GPU path traces the same rays in a compute
shader over the BVH of bvh.py.

Rays are traced in chunks on a small thread pool (one thread per core): embreex traces a call on
the thread that makes it and lets other threads run meanwhile, so chunks traced from two threads
use two cores.

embreex has no ray start distance (tnear): a caller that starts a ray on a surface moves its
origin off the surface first (`offset_origin`)."""

from __future__ import annotations

import os
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

# Rays per embreex call: large enough that the per-call overhead is small (a few microseconds),
# small enough that a chunk's arrays stay in cache-friendly tens of MB.
CHUNK_RAYS = 1 << 17


class RaysUnavailable(RuntimeError):
    """embreex could not be imported on this machine (the message says why)."""


def _embree():
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except Exception as exc:  # ImportError, or a wheel built for another CPU
        raise RaysUnavailable(f"the Embree ray engine (embreex) is unavailable: {type(exc).__name__}: {exc}") from exc
    return rtcore_scene, TriangleMesh


def available() -> tuple[bool, str]:
    """(whether CPU rays can be traced here, why not)."""
    try:
        _embree()
    except RaysUnavailable as exc:
        return False, str(exc)
    return True, ""


def worker_count() -> int:
    return max(1, min(os.cpu_count() or 1, 16))


@dataclass
class Hits:
    """What rays hit: primitive (triangle index, -1 for a miss), distance (metres along the unit
    direction; inf for a miss), unit geometric normal of the hit triangle (its winding's, not
    turned to face the ray), and the hit's barycentrics u, v along (v1 - v0, v2 - v0)."""

    primitive: np.ndarray  # int32 (N,)
    distance: np.ndarray  # float32 (N,)
    normal: np.ndarray  # float32 (N, 3)
    u: Optional[np.ndarray] = None  # float32 (N,)
    v: Optional[np.ndarray] = None


class CpuRayTracer:
    """The scene's triangles (T, 3, 3) in an Embree scene. Build once, trace many times."""

    def __init__(self, triangles: np.ndarray) -> None:
        rtcore_scene, TriangleMesh = _embree()
        self.triangles = np.ascontiguousarray(triangles, dtype=np.float32)
        self._scene = rtcore_scene.EmbreeScene()
        if len(self.triangles):
            TriangleMesh(self._scene, self.triangles)
        self._normals = _unit_normals(self.triangles)
        self._pool: Optional[ThreadPoolExecutor] = None
        self._keeps_pool = False
        self._pool_lock = threading.Lock()

    # The stages of one bake trace the same triangles (the surfaces' visibility, the gather, each
    # further bounce): Embree's BVH of the atrium's 108k triangles took 0.65 s per build in a
    # profile of its Final bake, built twice. One slot, tied to the triangle array itself: the
    # tracer is dropped with it, and another array (another scene, another frame) takes the slot.
    # Callers treat the triangles as read-only (SceneData does). A shared tracer keeps its pool
    # across `with` blocks (two bakes of one array may overlap); its threads go with the tracer.
    _shared: Optional[tuple] = None  # (weakref to the source array, its shape, the tracer)

    @classmethod
    def shared(cls, triangles: np.ndarray) -> "CpuRayTracer":
        """The tracer of this very array (built on first use). `with` on it only stops its pool."""
        slot = cls._shared
        if slot is not None and slot[0]() is triangles and slot[1] == triangles.shape:
            return slot[2]
        tracer = cls(triangles)
        tracer._keeps_pool = True
        try:
            reference = weakref.ref(triangles, lambda _: cls._forget(tracer))
        except TypeError:  # not weak-referenceable (a view of a buffer): not shared
            return tracer
        cls._shared = (reference, triangles.shape, tracer)
        return tracer

    @classmethod
    def _forget(cls, tracer: "CpuRayTracer") -> None:
        if cls._shared is not None and cls._shared[2] is tracer:
            cls._shared = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> "CpuRayTracer":
        return self

    def __exit__(self, *exc) -> None:
        if not self._keeps_pool:
            self.close()

    def map_chunks(self, function: Callable[[int, int], object], count: int, chunk: int) -> list:
        """function(start, stop) over [0, count) in chunks, on the pool; results in order."""
        ranges = [(s, min(s + chunk, count)) for s in range(0, count, chunk)]
        workers = worker_count()
        if workers == 1 or len(ranges) <= 1:
            return [function(a, b) for a, b in ranges]
        with self._pool_lock:  # two stages may trace at once (the gather beside the surfaces' pass 3)
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="lpv-rays")
            pool = self._pool
        return list(pool.map(lambda r: function(*r), ranges))

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Closest hits of rays (N, 3) float32 with unit directions, traced on the calling thread."""
        n = len(origins)
        if n == 0 or len(self.triangles) == 0:
            return Hits(np.full(n, -1, np.int32), np.full(n, np.inf, np.float32), np.zeros((n, 3), np.float32), np.zeros(n, np.float32),
                        np.zeros(n, np.float32))
        result = self._scene.run(np.ascontiguousarray(origins, dtype=np.float32),
                                 np.ascontiguousarray(directions, dtype=np.float32), output=1)
        primitive = result["primID"].astype(np.int32, copy=False)
        miss = primitive < 0
        distance = result["tfar"].astype(np.float32, copy=False)
        distance[miss] = np.inf
        normal = self._normals[np.maximum(primitive, 0)]
        normal[miss] = 0.0
        return Hits(primitive, distance, normal, result["u"], result["v"])

    def occluded(self, origins: np.ndarray, directions: np.ndarray, distances: Optional[np.ndarray] = None) -> np.ndarray:
        """bool (N,): whether something lies on each ray before `distances` (inf: anywhere)."""
        n = len(origins)
        if n == 0 or len(self.triangles) == 0:
            return np.zeros(n, dtype=bool)
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if distances is None:
            found = self._scene.run(o, d, query="OCCLUDED")
        else:
            found = self._scene.run(o, d, dists=np.ascontiguousarray(distances, dtype=np.float32), query="OCCLUDED")
        return np.asarray(found) >= 0  # the occluder's geometry id, -1 for a free ray


def _unit_normals(triangles: np.ndarray) -> np.ndarray:
    v = triangles.astype(np.float64)
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    return np.divide(cross, length, out=np.zeros_like(cross), where=length > 0.0).astype(np.float32)


def offset_origin(points: np.ndarray, normals: np.ndarray, scale: float) -> np.ndarray:
    """Points moved off their surface along its normal (facing the side the ray leaves from) by
    an amount that clears float32 rounding there: 2^-16 (8 float32 ulps) of the larger of their
    largest coordinate and `scale` (the scene's largest coordinate)."""
    magnitude = np.maximum(np.max(np.abs(points), axis=1, keepdims=True), np.float32(scale))
    return points + normals * (magnitude * np.float32(2.0**-16))

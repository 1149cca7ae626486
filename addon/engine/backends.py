"""Two backends behind one interface (the Mitsuba idea: one API, several implementations, one test
suite). Each method is one stage; the CPU backend passes numpy arrays between stages, the GPU
backend passes GPU-resident objects and offers `upload_*` / `read_*` so that tests can feed both
the same input and compare outputs stage by stage."""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from . import inject, lookup, occlusion, ordinates, probes, probes_gpu, propagate, rsm, settings
from .decision import Decision
from .gl import get_gpu
from .grid import Grid
from .rays import available as rays_available


class CpuBackend:
    name = "cpu"
    device = "numpy"

    def render_rsm(self, tris: rsm.RsmTriangles, view: rsm.RsmView) -> rsm.Rsm:
        return rsm.render_rsm_cpu(tris, view)

    def inject(self, rsms: list, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
        result = inject.inject_cpu(rsms, grid)
        return result.intensity_sh, result.flux_outside

    def geometry_volume(self, prepared: occlusion.SampledTriangles, grid: Grid) -> np.ndarray:
        return occlusion.geometry_volume_cpu(prepared, grid)

    def face_transmittance(self, blocking, grid: Grid) -> list:
        return occlusion.face_transmittance_cpu(blocking)

    def propagate(self, injected, transmittance, grid: Grid, iterations: int, reemission: str = settings.DEFAULT_REEMISSION, progress=None, *,
                  converge_fraction: float = 0.0):
        return propagate.propagate_cpu(injected, transmittance, iterations, reemission, progress, converge_fraction=converge_fraction)

    def propagate_ordinates(self, source: np.ndarray, transmittance, grid: Grid, iterations: int, directions, progress=None, *,
                            converge_fraction: float = 0.0):
        """Transport 'ordinates': the direction-preserving propagation of a source state (numpy in,
        ordinates.OrdinatesPropagation out, on both backends)."""
        return ordinates.propagate_cpu(source, transmittance, grid, iterations, directions, progress, converge_fraction=converge_fraction)

    def irradiance(self, volume: np.ndarray, grid: Grid, points, normals) -> np.ndarray:
        """The 'lpv' transport's lookup of an accumulated intensity volume (3, 4, nz, ny, nx)."""
        return lookup.irradiance_cpu(volume, grid, points, normals)

    def volume_irradiance(self, level, points, normals) -> np.ndarray:
        """One LightVolume level read with its own lookup."""
        return lookup.volume_irradiance_cpu(level, points, normals)

    def gather(self, scene, grid: Grid, probe_mask: np.ndarray, rays: int, progress=None, should_cancel=None, previous=None):
        """Transport 'rays': the probes' light (probes.gather_cpu, Embree): the first bounce, or
        with `previous` (a LightVolume level) the bounce after it."""
        return probes.gather_cpu(scene, grid, probe_mask, rays, progress, should_cancel, previous)

    def release(self, *objects) -> None:
        pass

    # numpy in, numpy out: the conversions are identities.
    def upload_rsm(self, value):
        return value

    def upload_grid(self, value):
        return value

    def read_rsm(self, value):
        return value

    def read_grid(self, value, grid: Grid, components: int):
        return value

    def read_transmittance(self, value, grid: Grid):
        return value

    def upload_transmittance(self, value: list, grid: Grid) -> list:
        return value


class GpuBackend:
    name = "gpu"

    def __init__(self, gpu, propagation_kernel: str = propagate.DEFAULT_GPU_KERNEL):
        self.gpu = gpu
        self.device = gpu.describe()
        self.propagation_kernel = propagation_kernel  # propagate.GPU_KERNELS

    def render_rsm(self, tris, view):
        return rsm.render_rsm_gpu(self.gpu, tris, view)

    def inject(self, rsms: list, grid: Grid):
        return inject.inject_gpu(self.gpu, rsms, grid)

    def geometry_volume(self, prepared, grid: Grid):
        return occlusion.geometry_volume_gpu(self.gpu, prepared, grid)

    def face_transmittance(self, blocking_buffer, grid: Grid) -> list:
        return occlusion.face_transmittance_gpu(self.gpu, blocking_buffer, grid)

    def propagate(self, injected_buffer, transmittance, grid: Grid, iterations: int, reemission: str = settings.DEFAULT_REEMISSION,
                  progress=None, *, converge_fraction: float = 0.0):
        injected_sh = self.read_grid(injected_buffer, grid, 4)
        injected_flux, injected_peak = propagate.total_flux(injected_sh), propagate.state_peak(injected_sh)
        del injected_sh  # not held while propagating (48 B per cell)
        run = propagate.PropagationGpu(self.gpu, grid, injected_buffer, transmittance, reemission, self.propagation_kernel,
                                       injected_peak=injected_peak)
        try:
            run.run(iterations, progress, converge_fraction)
            return run.read(injected_flux)
        finally:
            run.release()

    def propagate_ordinates(self, source: np.ndarray, transmittance, grid: Grid, iterations: int, directions, progress=None, *,
                            converge_fraction: float = 0.0):
        run = ordinates.OrdinatesGpu(self.gpu, grid, source, transmittance, directions)
        try:
            run.run(iterations, progress, converge_fraction)
            return run.read()
        finally:
            run.release()

    def irradiance(self, volume: np.ndarray, grid: Grid, points, normals) -> np.ndarray:
        buf = self.upload_grid(volume)
        try:
            return lookup.irradiance_gpu(self.gpu, buf, grid, points, normals)
        finally:
            buf.release()

    def volume_irradiance(self, level, points, normals) -> np.ndarray:
        """One LightVolume level read with its own lookup: the 'lpv' intensity through lookup.comp,
        radiance SH9 ('visible' or 'offset') through lookup_probes.comp (probes_gpu.py). A level
        too large for this GPU's storage buffers is read on the CPU."""
        if level.lookup == "offset" and level.intensity_sh is not None:
            e = self.irradiance(level.intensity_sh, level.grid, points, normals)
            return (e * lookup.bounds_fade(level.grid, points)[:, None]).astype(np.float32)
        try:
            return probes_gpu.volume_irradiance_gpu(self.gpu, level, points, normals)
        except probes_gpu.GpuLimitExceeded:
            return lookup.volume_irradiance_cpu(level, points, normals)

    def gather(self, scene, grid: Grid, probe_mask: np.ndarray, rays: int, progress=None, should_cancel=None, previous=None):
        """Transport 'rays' in gather_probes.comp over the BVH of bvh.py (probes_gpu.gather_gpu);
        a scene or volume too large for this GPU's storage buffers is gathered on the CPU."""
        try:
            return probes_gpu.gather_gpu(self.gpu, scene, grid, probe_mask, rays, progress, should_cancel, previous)
        except probes_gpu.GpuLimitExceeded:
            return probes.gather_cpu(scene, grid, probe_mask, rays, progress, should_cancel, previous)

    def release(self, *objects) -> None:
        for obj in objects:
            if isinstance(obj, (list, tuple)):
                self.release(*obj)
            elif obj is not None and hasattr(obj, "release"):
                obj.release()

    def upload_rsm(self, value: rsm.Rsm) -> rsm.RsmGpu:
        return rsm.RsmGpu.upload(self.gpu, value)

    def upload_grid(self, value: np.ndarray):
        return self.gpu.ctx.buffer(np.ascontiguousarray(value, dtype=np.float32).tobytes())

    def read_rsm(self, value: rsm.RsmGpu) -> rsm.Rsm:
        return value.read()

    def read_grid(self, buffer, grid: Grid, components: int, corners: bool = False) -> np.ndarray:
        nx, ny, nz = grid.dims
        if corners:
            nx, ny, nz = nx + 1, ny + 1, nz + 1
        data = np.frombuffer(buffer.read(), dtype=np.float32)
        if components == 6:  # the geometry volume: (6, nz+1, ny+1, nx+1)
            return data.reshape(6, nz, ny, nx).copy()
        return data.reshape(3, components, nz, ny, nx).copy()

    def read_transmittance(self, buffers: list, grid: Grid) -> list:
        nx, ny, nz = grid.dims
        out = []
        for axis, buf in enumerate(buffers):
            dims = [nz, ny, nx]
            dims[2 - axis] -= 1
            count = int(np.prod(dims))
            out.append(np.frombuffer(buf.read(), dtype=np.float32)[: 5 * count].reshape([5] + dims).copy())
        return out

    def upload_transmittance(self, arrays: list, grid: Grid) -> list:
        """The inverse of read_transmittance (buffers of at least 16 bytes, as the stage makes)."""
        out = []
        for array in arrays:
            data = np.ascontiguousarray(array, dtype=np.float32).tobytes()
            out.append(self.gpu.ctx.buffer(data) if len(data) >= 16 else self.gpu.ctx.buffer(reserve=16))
        return out


# Software OpenGL renderers (Mesa's llvmpipe and softpipe run the compute shaders on the CPU).
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast")


def is_software(gpu) -> bool:
    return any(name in gpu.renderer.lower() for name in SOFTWARE_RENDERERS)


def select_backend(requested: str, transport: str = "lpv") -> tuple[object, str]:
    """(backend, reason). 'auto' takes the GPU where an OpenGL 4.3 context can be had, except
    for the 'rays' transport on a software renderer: there Embree traces the probes' rays on the
    same cores about twice as fast as the compute shader does (tests/test_probes_gpu.py's
    measurement on llvmpipe: 0.7 against 0.3 M primary rays/s). 'gpu' without a context is an
    error, since the user asked for it."""
    embree, no_embree = rays_available()
    if requested == "cpu":
        if transport == "rays" and not embree:
            raise RuntimeError(f"the CPU backend cannot trace the rays transport here: {no_embree}; use the GPU backend or transport 'lpv'")
        return CpuBackend(), "cpu backend requested"
    gpu, failure = get_gpu()
    if gpu is not None:
        if requested == "gpu":
            return GpuBackend(gpu), "gpu backend requested"
        if transport == "rays" and is_software(gpu) and embree:
            return CpuBackend(), f"{gpu.describe()} is a software renderer: Embree traces the rays faster on the same cores"
        return GpuBackend(gpu), f"OpenGL 4.3 context available: {gpu.describe()}"
    if requested == "gpu":
        raise RuntimeError(f"the GPU backend was requested but is unavailable: {failure}")
    if transport == "rays" and not embree:
        raise RuntimeError(f"the rays transport needs Embree or an OpenGL 4.3 GPU, and neither is here ({no_embree}; {failure}): "
                           "use transport 'lpv'")
    return CpuBackend(), f"fell back to numpy: {failure}"


def transport_decision(transport: str, backend: str = "auto") -> tuple[str, str]:
    """(transport, why) for Settings.transport: the settings' own, or for 'auto' the one the
    machine can run most accurately. Measured against Cycles (python -m tools.accuracy.presets and
    tools.accuracy.transports, docs/accuracy.md), the rays transport at Final was 1.5-4x closer
    than the ordinates one at 32^3 on every sample scene (6.3-29.6% against 14.3-45.7% relative
    RMSE) in about the same bake time, and exactly dark in the sealed room where the propagating
    transports leak; it needs a ray tracer: Embree (embreex) on the CPU or the GPU backend's BVH
    shader. Without one the ordinates transport (numpy and the shadow maps only) bakes instead."""
    if transport != settings.AUTO:
        return transport, "set in the settings"
    embree, no_embree = rays_available()
    if embree and backend != "gpu":
        return "rays", ("Embree traces the rays here: the rays transport was 1.5-4x closer to Cycles than the ordinates one "
                        "on every sample scene, and exactly dark in a sealed room")
    if backend != "cpu":
        gpu, failure = get_gpu()
        if gpu is not None:
            return "rays", (f"the GPU ({gpu.describe()}) traces the rays: the rays transport was 1.5-4x closer to Cycles than the "
                            "ordinates one on every sample scene, and exactly dark in a sealed room")
        if backend == "gpu":
            return "rays", f"the GPU backend was requested (unavailable: {failure}); the rays transport is the most accurate"
        no_gpu = f"; no GPU either: {failure}"
    else:
        no_gpu = " (the CPU backend was requested)"
    return "ordinates", f"no ray tracer for the rays transport: {no_embree}{no_gpu}; the ordinates transport needs none"


def with_transport(settings_: settings.Settings) -> tuple[settings.Settings, Decision]:
    """The settings with their transport decided (transport_decision: 'auto' becomes the transport
    the machine runs most accurately), and the decision, which a bake's plan records first.
    Everything that plans from settings (bake, sequence.plan_sequence, the add-on's frames and
    preview) decides the transport through here first."""
    transport, why = transport_decision(settings_.transport, settings_.backend)
    return dataclasses.replace(settings_, transport=transport), Decision("transport", transport, why, settings_.transport == settings.AUTO)


def gpu_backend() -> Optional[GpuBackend]:
    gpu, _ = get_gpu()
    return GpuBackend(gpu) if gpu is not None else None

"""The pipeline: strings the stages together on one backend and times them. No maths here."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Callable, Optional

import numpy as np

from . import memory, occlusion, propagate, rsm
from .backends import CpuBackend, select_backend
from .grid import grid_for
from .scene import SceneData, SceneError
from .settings import Settings
from .volume import LightVolume

STAGES = ("rsm", "inject", "geometry", "propagate")


class BakeCancelled(Exception):
    """Raised between stages (and between propagation steps) when `should_cancel` says so."""


ProgressFn = Callable[[str, float], None]


def bake(
    scene: SceneData,
    settings: Optional[Settings] = None,
    progress: Optional[ProgressFn] = None,
    should_cancel: Optional[Callable[[], bool]] = None,
) -> LightVolume:
    """Bake the light volume of `scene`. progress(stage, fraction of the whole bake) is called as
    work proceeds; should_cancel() is polled between stages and steps. With backend 'auto', a GPU
    failure mid-bake falls back to numpy, and the reason is kept in stats."""
    settings = settings or Settings()
    if len(scene.triangles) == 0:
        raise SceneError("the scene has no triangles: there is nothing for the sun to light (add a mesh)")
    backend, reason = select_backend(settings.backend)
    try:
        return _bake_on(backend, reason, scene, settings, progress, should_cancel)
    except BakeCancelled:
        raise
    except Exception as exc:
        if backend.name != "gpu" or settings.backend != "auto" or not _is_gl_error(exc):
            raise
        reason = f"the GPU failed mid-bake ({type(exc).__name__}: {exc}); fell back to numpy"
        return _bake_on(CpuBackend(), reason, scene, settings, progress, should_cancel)


def _is_gl_error(exc: Exception) -> bool:
    # moderngl.Error is defined in its C module `_moderngl`: strip the underscore before comparing.
    return type(exc).__module__.lstrip("_").startswith(("moderngl", "glcontext")) or "GL" in type(exc).__name__


def _bake_on(backend, reason, scene, settings, progress, should_cancel) -> LightVolume:
    grid = grid_for(scene.bounds(), settings.bounds, settings.resolution)
    # Before anything is allocated: refuse a bake that cannot fit (memory.BakeTooLarge).
    estimate = memory.check_budget(grid, settings, scene, backend.name)
    seconds: dict[str, float] = {}
    # Progress weights: propagation dominates; the rest share the first fifth.
    weights = {"rsm": 0.05, "inject": 0.05, "geometry": 0.1, "propagate": 0.8}

    def report(stage: str, fraction: float) -> None:
        if progress is not None:
            done = sum(weights[s] for s in STAGES[: STAGES.index(stage)])
            progress(stage, done + weights[stage] * fraction)

    def check_cancel() -> None:
        if should_cancel is not None and should_cancel():
            raise BakeCancelled("the bake was cancelled")

    @contextmanager
    def stage(name: str):
        check_cancel()
        report(name, 0.0)
        start = time.perf_counter()
        yield
        seconds[name] = time.perf_counter() - start
        report(name, 1.0)

    live = []  # GPU objects to release whatever happens
    try:
        with stage("rsm"):
            rsms = []
            texel_sizes = []
            for sun in scene.suns:
                view = rsm.make_view(grid, scene, sun, settings.rsm_size)
                rsms.append(backend.render_rsm(rsm.prepare_triangles(scene, sun, view), view))
                texel_sizes.append(view.texel_size)
            live.extend(rsms)
        with stage("inject"):
            injected, flux_outside = backend.inject(rsms, grid)
            live.append(injected)
            backend.release(*rsms)
        transmittance = None
        with stage("geometry"):
            if settings.occlusion:
                prepared = occlusion.prepare_triangles(scene.triangles, grid)
                blocking = backend.geometry_volume(prepared, grid)
                transmittance = backend.face_transmittance(blocking, grid)
                backend.release(blocking)
                live.append(transmittance)
        with stage("propagate"):

            def step_done(k: int, total: int) -> None:
                report("propagate", k / total)
                check_cancel()

            result = backend.propagate(injected, transmittance, grid, settings.iterations, settings.reemission, step_done)
    finally:
        backend.release(*live)

    injected_flux = result.flux_injected
    seconds["total"] = sum(seconds[s] for s in STAGES)
    stats = {
        "backend": backend.name,
        "backend_reason": reason,
        "device": backend.device,
        "grid": grid.to_json(),
        "cells": grid.cell_count,
        "iterations": settings.iterations,
        "rsm_size": settings.rsm_size,
        "rsm_texel_size": texel_sizes,
        "occlusion": settings.occlusion,
        "suns": len(scene.suns),
        "triangles": int(len(scene.triangles)),
        "seconds": seconds,
        "memory_estimate_bytes": estimate["peak"],
        "warnings": list(getattr(scene, "warnings", [])),
        "flux": {
            "reflected_in_rsm": _rgb(injected_flux + flux_outside),
            "injected": _rgb(injected_flux),
            "outside_grid_at_injection": _rgb(flux_outside),
            "occluded": _rgb(result.flux_occluded),
            "left_grid": _rgb(result.flux_left_grid),
            "redistributed_by_clamp": _rgb(result.flux_redistributed),
            "in_last_step": _rgb(propagate.total_flux(result.final)),
        },
    }
    return LightVolume(grid, result.accumulated, stats)


def _rgb(values) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float64).reshape(3)]

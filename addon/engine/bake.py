"""The pipeline: plans the bake, strings the stages together on one backend and times them. No
maths here."""

from __future__ import annotations

import dataclasses
import functools
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Callable, Optional

import numpy as np

from . import bounce, inject, memory, occlusion, ordinates, planner, propagate, rsm, visibility
from .backends import CpuBackend, select_backend, with_transport
from .cache import StageCache, content_key
from .report import BakeReport, FluxReport, LevelReport
from .scene import SceneData, SceneError
from .settings import AUTO, Settings
from .volume import LightVolume

STAGES = ("plan", "rsm", "inject", "occlusion", "propagate", "bounces")  # transport 'lpv', in the order they run
RAYS_STAGES = ("plan", "surfaces", "gather", "bounces")  # transport 'rays' (visibility.py, probes.py)


class BakeCancelled(Exception):
    """Raised between stages (and between propagation steps) when `should_cancel` says so."""


ProgressFn = Callable[[str, float], None]


def bake(
    scene: SceneData,
    settings: Optional[Settings] = None,
    progress: Optional[ProgressFn] = None,
    should_cancel: Optional[Callable[[], bool]] = None,
    cache: Optional[StageCache] = None,
    layout: Optional[planner.VolumeLayout] = None,
) -> LightVolume:
    """Bake the light volume of `scene`. progress(stage, fraction of the whole bake) is called as
    work proceeds; should_cancel() is polled between stages and steps. With backend 'auto', a GPU
    failure mid-bake falls back to numpy, and the reason is kept in the report. `cache`: stage
    results on disk (cache.py) to reuse and to fill. `layout`: the grids to fill, already decided
    (a frame sequence's, engine.sequence.plan_sequence); None: the planner decides them. Raises
    planner.NothingToBake (a SceneError) when the sun lights nothing that reflects light."""
    settings = settings or Settings()
    if len(scene.triangles) == 0:
        raise SceneError("the scene has no triangles: there is nothing for the sun to light (add a mesh)")
    settings, choice = with_transport(settings)
    backend, reason = select_backend(settings.backend, settings.transport)
    try:
        return _bake_on(backend, reason, scene, settings, progress, should_cancel, cache, layout, choice)
    except (BakeCancelled, SceneError):
        raise
    except Exception as exc:
        if backend.name != "gpu" or settings.backend != "auto" or not _is_gl_error(exc):
            raise
        reason = f"the GPU failed mid-bake ({type(exc).__name__}: {exc}); fell back to numpy"
        # The same layout: a sequence keeps its grid (memory.check_budget refuses it if numpy's
        # buffers do not fit).
        return _bake_on(CpuBackend(), reason, scene, settings, progress, should_cancel, cache, layout, choice)


def _is_gl_error(exc: Exception) -> bool:
    # moderngl.Error is defined in its C module `_moderngl`: strip the underscore before comparing.
    return type(exc).__module__.lstrip("_").startswith(("moderngl", "glcontext")) or "GL" in type(exc).__name__


def _bake_on(backend, reason, scene, settings, progress, should_cancel, cache, layout=None, choice=None) -> LightVolume:
    seconds: dict[str, float] = {}
    # Progress weights: propagation (the gather) dominates; the rest share what is left.
    # Extra bounces take the share of propagation they may need only when they may run.
    more = settings.bounces == AUTO or settings.bounces > 1
    if settings.transport == "rays":
        order = RAYS_STAGES
        weights = {"plan": 0.02, "surfaces": 0.08, "gather": 0.6 if more else 0.9, "bounces": 0.3 if more else 0.0}
    else:
        order = STAGES
        weights = {"plan": 0.02, "rsm": 0.04, "inject": 0.04, "occlusion": 0.1, "propagate": 0.6 if more else 0.8,
                   "bounces": 0.2 if more else 0.0}

    def report(stage: str, fraction: float) -> None:
        if progress is not None:
            done = sum(weights[s] for s in order[: order.index(stage)])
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
        seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - start
        report(name, 1.0)

    stage.report, stage.check_cancel = report, check_cancel  # for the transports' inner loops

    with stage("plan"):
        the_plan = planner.plan(scene, settings, backend.name, layout)
        if choice is not None:
            the_plan.decisions.insert(0, choice)
    if the_plan.levels:
        return _bake_cascades(backend, reason, scene, settings, the_plan, seconds["plan"], progress, should_cancel, cache)
    settings, grid = the_plan.settings, the_plan.grid
    # Before anything is allocated: refuse a bake that cannot fit (memory.BakeTooLarge).
    estimate = memory.check_budget(grid, settings, scene, backend.name)
    triangles, albedo, suns, grid_json = scene.triangles, scene.albedo, scene.sun_parameters(), grid.to_json()
    result_fields = {k: v for k, v in dataclasses.asdict(settings).items() if k not in ("memory_budget_bytes", "backend")}
    volume_key = content_key("volume", triangles, albedo, suns, grid_json, result_fields, backend.name)
    if cache is not None:
        hit = cache.load("volume", volume_key)
        if hit is not None:
            hit = LightVolume.from_arrays(hit, "the stage cache")
            hit.report = dataclasses.replace(hit.report, reused=["volume"], seconds={"plan": seconds["plan"], "total": seconds["plan"]},
                                             backend_reason=reason, plan=the_plan.to_json() + hit.report.plan[len(the_plan.decisions):])
            return hit
    if settings.transport == "rays":
        volume = _bake_rays(backend, reason, scene, settings, the_plan, estimate, seconds, stage, report, should_cancel, cache)
    elif settings.transport == "ordinates":
        volume = _bake_ordinates(backend, reason, scene, settings, the_plan, estimate, seconds, stage, cache)
    else:
        volume = _bake_lpv(backend, reason, scene, settings, the_plan, estimate, seconds, stage, cache)
    if cache is not None:
        cache.store("volume", volume_key, volume.to_arrays())
    return volume


def _bake_lpv(backend, reason, scene, settings, the_plan, estimate, seconds, stage, cache) -> LightVolume:
    """Transport 'lpv': shadow maps, injection, geometry volume, propagation, further bounces."""
    grid = the_plan.grid
    reused: list[str] = []
    triangles, albedo, suns, grid_json = scene.triangles, scene.albedo, scene.sun_parameters(), grid.to_json()

    live = []  # GPU objects to release whatever happens
    try:
        light_key = content_key("light", triangles, albedo, suns, grid_json, settings.rsm_size, backend.name)
        light = cache.load("light", light_key) if cache is not None else None
        if light is not None:
            reused.append("light")
            injected_sh = light["injected"]
            with stage("inject"):
                injected = backend.upload_grid(injected_sh)
                live.append(injected)
            flux_outside, texel_sizes = light["flux_outside"], [float(t) for t in light["texel_sizes"]]
        else:
            rsms, texel_sizes = _shadow_maps(backend, scene, grid, settings, stage)
            live.extend(rsms)
            with stage("inject"):
                injected, flux_outside = backend.inject(rsms, grid)
                live.append(injected)
                backend.release(*rsms)
            # Read once (on the CPU backend it is the array itself): the cache and the check below.
            injected_sh = backend.read_grid(injected, grid, 4)
            if cache is not None:
                cache.store("light", light_key, {"injected": injected_sh, "flux_outside": np.asarray(flux_outside),
                                                 "texel_sizes": np.asarray(texel_sizes)})
        if float(np.sum(flux_outside)) + float(np.sum(injected_sh[:, 0])) == 0.0:
            raise planner.NothingToBake(planner.nothing_lit_message(scene))
        transmittance = _face_transmittance(backend, scene, grid, settings, stage, cache, reused)
        live.append(transmittance)

        def propagate_bounce(start, stage_name: str):
            def step_done(k: int, total: int) -> None:
                stage.report(stage_name, k / total)
                stage.check_cancel()

            return backend.propagate(start, transmittance, grid, settings.iterations, settings.reemission, step_done,
                                     converge_fraction=settings.converge_fraction)

        with stage("propagate"):
            result = propagate_bounce(injected, "propagate")
        if settings.converge_fraction > 0.0:
            stopped = "converged" if result.iterations_run < settings.iterations else "reached the cap"
            the_plan.decide("iterations_run", result.iterations_run,
                            f"{stopped} after {result.iterations_run} of at most {settings.iterations} steps", True)
        accumulated, bounces = _more_bounces(backend, scene, grid, settings, result, propagate_bounce, stage, the_plan)
    finally:
        backend.release(*live)

    injected_flux = result.flux_injected
    seconds["total"] = sum(seconds.get(s, 0.0) for s in STAGES)
    report = BakeReport(
        backend=backend.name,
        backend_reason=reason,
        device=backend.device,
        grid=grid.to_json(),
        cells=grid.cell_count,
        iterations=result.iterations_run,
        iterations_cap=settings.iterations,
        rsm_size=settings.rsm_size,
        rsm_texel_size=texel_sizes,
        occlusion=settings.occlusion,
        bounces=len(bounces),
        bounce_flux=bounces,
        suns=len(scene.suns),
        triangles=int(len(scene.triangles)),
        seconds=seconds,
        memory_estimate_bytes=estimate["peak"],
        warnings=list(getattr(scene, "warnings", [])),
        plan=the_plan.to_json(),
        reused=reused,
        flux=FluxReport(
            reflected_in_rsm=_rgb(injected_flux + flux_outside),
            injected=_rgb(injected_flux),
            outside_grid_at_injection=_rgb(flux_outside),
            occluded=_rgb(result.flux_occluded),
            left_grid=_rgb(result.flux_left_grid),
            redistributed_by_clamp=_rgb(result.flux_redistributed),
            in_last_step=_rgb(propagate.total_flux(result.final)),
        ),
    )
    return LightVolume.from_intensity(grid, accumulated, report)


def _shadow_maps(backend, scene, grid, settings, stage) -> tuple[list, list[float]]:
    """Stage 'rsm': one reflective shadow map per sun (on the backend), and their texel sizes."""
    with stage("rsm"):
        rsms = []
        texel_sizes = []
        for sun in scene.suns:
            view = rsm.make_view(grid, scene, sun, settings.rsm_size)
            rsms.append(backend.render_rsm(rsm.prepare_triangles(scene, sun, view), view))
            texel_sizes.append(view.texel_size)
    return rsms, texel_sizes


def _face_transmittance(backend, scene, grid, settings, stage, cache, reused: list):
    """Stage 'occlusion': the geometry volume's face transmittance (on the backend), from the stage
    cache where it is there; None without occlusion."""
    if not settings.occlusion:
        return None
    geometry_key = content_key("occlusion", scene.triangles, grid.to_json(), backend.name)
    geometry = cache.load("occlusion", geometry_key) if cache is not None else None
    with stage("occlusion"):
        if geometry is not None:
            reused.append("occlusion")
            return backend.upload_transmittance([geometry[f"axis{a}"] for a in range(3)], grid)
        prepared = occlusion.prepare_triangles(scene.triangles, grid)
        blocking = backend.geometry_volume(prepared, grid)
        transmittance = backend.face_transmittance(blocking, grid)
        backend.release(blocking)
        if cache is not None:
            arrays = backend.read_transmittance(transmittance, grid)
            cache.store("occlusion", geometry_key, {f"axis{a}": arrays[a] for a in range(3)})
    return transmittance


def _load_surfaces(cache, key: str, reused: list):
    """The surfaces stage's result (visibility.SurfaceData) from the stage cache, or None."""
    cached = cache.load("surfaces", key) if cache is not None else None
    if cached is None:
        return None
    reused.append("surfaces")
    return visibility.SurfaceData(cached["probe_mask"], cached["planes"], int(cached["dropped_planes"]), int(cached["samples"]),
                                  cached.get("plane_visibility"), cached.get("anchors"))


def _store_surfaces(cache, key: str, surfaces: visibility.SurfaceData) -> None:
    if cache is None:
        return
    arrays = {"probe_mask": surfaces.probe_mask, "planes": surfaces.planes,
              "dropped_planes": np.array(surfaces.dropped_planes), "samples": np.array(surfaces.samples)}
    if surfaces.plane_visibility is not None:
        arrays["plane_visibility"] = surfaces.plane_visibility
        arrays["anchors"] = surfaces.anchors
    cache.store("surfaces", key, arrays)


def _bake_ordinates(backend, reason, scene, settings, the_plan, estimate, seconds, stage, cache) -> LightVolume:
    """Transport 'ordinates': shadow maps, their texels injected into fixed directions, the
    geometry volume, direction-preserving propagation (ordinates.py); further bounces re-emitted
    from the surfaces lit by the bounce before (bounce.reemitted_vpls) and propagated alike."""
    grid = the_plan.grid
    directions = ordinates.cube_directions(settings.ordinate_resolution)
    reused: list[str] = []
    live = []  # GPU objects to release whatever happens
    try:
        rsms, texel_sizes = _shadow_maps(backend, scene, grid, settings, stage)
        live.extend(rsms)
        with stage("inject"):
            source, flux_outside = ordinates.inject_vpls(*inject.rsm_vpls([backend.read_rsm(r) for r in rsms]), grid, directions)
        backend.release(*rsms)
        live = []
        if float(np.sum(flux_outside)) + float(np.sum(source, dtype=np.float64)) == 0.0:
            raise planner.NothingToBake(planner.nothing_lit_message(scene))
        transmittance = None
        with stage("occlusion"):
            if settings.occlusion:
                key = content_key("axis occlusion", scene.triangles, grid.to_json())
                stored = cache.load("occlusion", key) if cache is not None else None
                if stored is not None:
                    reused.append("occlusion")
                    transmittance = [stored[f"axis{a}"] for a in range(3)]
                else:
                    transmittance = occlusion.axis_face_transmittance(occlusion.prepare_triangles(scene.triangles, grid), grid)
                    if cache is not None:
                        cache.store("occlusion", key, {f"axis{a}": transmittance[a] for a in range(3)})
            # The volume is read as the rays transport's probes are (lookup 'visible'), every cell
            # centre a probe: a shading point weighs out the cells across the surfaces of its dual
            # cell, where the half-cell offset lookup read the light on a wall's other side.
            # Measured against one-bounce Cycles at 32^3: plane_room 209% -> 46%, courtyard 21.3% ->
            # 14.3%, cornell_open 21.6% -> 19.0%, window_room 23.8% -> 23.0%. The surfaces are the rays
            # transport's (the same stage cache entry); only the probe mask differs.
            surfaces_key = content_key("surfaces", scene.triangles, grid.to_json())
            surfaces = _load_surfaces(cache, surfaces_key, reused)
            if surfaces is None:
                surfaces = visibility.first_pass(scene.triangles, grid).finish()
                _store_surfaces(cache, surfaces_key, surfaces)
            surfaces = dataclasses.replace(surfaces, probe_mask=np.ones(grid.shape_zyx, dtype=bool))

        def propagate_bounce(start, stage_name: str):
            def step_done(k: int, total: int) -> None:
                stage.report(stage_name, k / total)
                stage.check_cancel()

            return backend.propagate_ordinates(start, transmittance, grid, settings.iterations, directions, step_done,
                                               converge_fraction=settings.converge_fraction)

        with stage("propagate"):
            first = propagate_bounce(source, "propagate")
        del source
        if settings.converge_fraction > 0.0:
            stopped = "converged" if first.iterations_run < settings.iterations else "reached the cap"
            the_plan.decide("iterations_run", first.iterations_run,
                            f"{stopped} after {first.iterations_run} of at most {settings.iterations} steps", True)
        radiance = [ordinates.to_radiance_sh(first.accumulated, directions)]
        fluxes = [_rgb(first.flux_injected)]
        total = radiance[0].astype(np.float64)
        wanted = settings.bounces
        limit = planner.MAX_AUTO_BOUNCES if wanted == AUTO else wanted
        why, tail_rgb = "set in the settings", [0.0, 0.0, 0.0]
        if limit > 1:
            with stage("bounces"):
                samples = bounce.surface_samples(scene, grid)
                while len(radiance) < limit:
                    level = probe_level(grid, surfaces, radiance[-1])  # read as the result is
                    start = np.zeros(ordinates.state_shape(grid, directions), dtype=np.float32)
                    emitted = np.zeros(3)
                    for positions, normals, vpl_flux, chunk_flux in bounce.reemitted_vpls(
                            functools.partial(backend.volume_irradiance, level), samples):
                        start += ordinates.inject_vpls(positions, normals, vpl_flux, grid, directions)[0]
                        emitted += chunk_flux
                    fraction = bounce.estimated_extra_fraction(emitted, np.sum(fluxes, axis=0))
                    result = propagate_bounce(start, "bounces")
                    del start
                    radiance.append(ordinates.to_radiance_sh(result.accumulated, directions))
                    fluxes.append(_rgb(result.flux_injected))
                    total += radiance[-1]
                    if wanted == AUTO:
                        why, stop = _auto_bounce(len(radiance), fraction, settings.bounce_threshold, limit, "propagated")
                        if stop:
                            break
                if wanted == AUTO and len(radiance) >= 2:
                    tail_rgb, why = _add_tail(total, radiance[-2], radiance[-1], scene, why)
        the_plan.decide("bounces", len(radiance), why, wanted == AUTO and limit > 1)
    finally:
        backend.release(*live)
    seconds["total"] = sum(seconds.get(s, 0.0) for s in STAGES)
    report = BakeReport(
        backend=backend.name, backend_reason=reason, device=backend.device, grid=grid.to_json(), cells=grid.cell_count,
        iterations=first.iterations_run, iterations_cap=settings.iterations, rsm_size=settings.rsm_size, rsm_texel_size=texel_sizes,
        occlusion=settings.occlusion, bounces=len(radiance), bounce_flux=fluxes, bounce_tail=tail_rgb, suns=len(scene.suns),
        triangles=int(len(scene.triangles)), seconds=seconds, memory_estimate_bytes=estimate["peak"],
        warnings=list(getattr(scene, "warnings", [])), plan=the_plan.to_json(), reused=reused, transport="ordinates",
        flux=FluxReport(
            reflected_in_rsm=_rgb(first.flux_injected + flux_outside),
            injected=_rgb(first.flux_injected),
            outside_grid_at_injection=_rgb(flux_outside),
            occluded=_rgb(first.flux_occluded),
            left_grid=_rgb(first.flux_left_grid),
            redistributed_by_clamp=[0.0, 0.0, 0.0],  # nothing is clamped: the radiance never goes negative
            in_last_step=_rgb(ordinates.total_flux(first.final, grid, directions)),
        ),
    )
    volume = probe_level(grid, surfaces, total.astype(np.float32))
    volume.report = report
    return volume


def _bake_rays(backend, reason, scene, settings, the_plan, estimate, seconds, stage, report, should_cancel, cache) -> LightVolume:
    """Transport 'rays': the surfaces' probe mask and planes (visibility.py), the probes' first
    bounce traced against the triangles (probes.py), further bounces traced again from the
    probes with the previous bounce's light on the surfaces they hit."""
    grid = the_plan.grid
    reused: list[str] = []
    surfaces = first_pass = None
    with stage("surfaces"):
        surfaces_key = content_key("surfaces", scene.triangles, grid.to_json())
        surfaces = _load_surfaces(cache, surfaces_key, reused)
        if surfaces is None:
            first_pass = visibility.first_pass(scene.triangles, grid)

    def gathered(stage_name: str, previous=None, probe_mask=None):
        mask = surfaces.probe_mask if probe_mask is None else probe_mask
        rays = settings.rays if previous is None else further_bounce_rays(settings.rays)
        result = backend.gather(scene, grid, mask, rays, lambda f: report(stage_name, f), should_cancel, previous)
        if result is None:
            raise BakeCancelled("the bake was cancelled")
        return result

    if first_pass is not None:
        # The gather needs only pass 1's probe mask, and the surfaces' passes 2 and 3 nothing of the
        # gather: they run side by side. Pass 2 is numpy on one thread, so the gather's ray threads
        # keep both cores busy beside it. "gather" is the time until both are done, "surfaces" pass 1.
        helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lpv-surfaces")
        try:
            with stage("gather"):
                rest = helper.submit(first_pass.finish)
                first = gathered("gather", probe_mask=first_pass.probe_mask)
                surfaces = rest.result()
        finally:
            helper.shutdown(wait=False)  # a failed or cancelled gather does not wait for the surfaces
        _store_surfaces(cache, surfaces_key, surfaces)
    else:
        with stage("gather"):
            first = gathered("gather")
    if not np.any(first.radiance_sh[:, 0] > 0.0):
        raise planner.NothingToBake(planner.nothing_lit_message(scene))

    def level(radiance_sh) -> LightVolume:
        return probe_level(grid, surfaces, radiance_sh)

    results = [first]
    total = first.radiance_sh.astype(np.float64)
    wanted = settings.bounces
    limit = planner.MOST_AUTO_BOUNCES if wanted == AUTO else wanted
    why = "set in the settings"
    tail_rgb = [0.0, 0.0, 0.0]
    if limit > 1:
        with stage("bounces"):
            while len(results) < limit:
                result = gathered("bounces", level(results[-1].radiance_sh))
                fraction = light_gain(result.radiance_sh, total)
                # A bounce gathered is kept even when it falls under the threshold: it cost its
                # rays already, and leaving it out would only lose its light.
                results.append(result)
                total += result.radiance_sh
                if wanted == AUTO:
                    why, stop = _auto_bounce(len(results), fraction, settings.bounce_threshold, None, "gathered",
                                             "of the light before it at the mean probe (light_gain)")
                    if not stop and len(results) >= planner.MAX_AUTO_BOUNCES:
                        why, stop = _tail_settles(why, results, fraction, scene, limit)
                    if stop:
                        break
            if wanted == AUTO and len(results) >= 2:
                tail_rgb, why = _add_tail(total, results[-2].radiance_sh, results[-1].radiance_sh, scene, why)
    the_plan.decide("bounces", len(results), why, wanted == AUTO and limit > 1)
    seconds["total"] = sum(seconds.get(s, 0.0) for s in RAYS_STAGES)
    volume = level(total.astype(np.float32))
    volume.report = BakeReport(
        backend=backend.name, backend_reason=reason, device=backend.device, grid=grid.to_json(), cells=grid.cell_count,
        bounces=len(results), bounce_flux=[_band0_rgb(r.radiance_sh) for r in results], bounce_tail=tail_rgb, suns=len(scene.suns),
        triangles=int(len(scene.triangles)), seconds=seconds, memory_estimate_bytes=estimate["peak"],
        warnings=list(getattr(scene, "warnings", [])), plan=the_plan.to_json(), reused=reused, transport="rays",
        probes=first.probes, rays_per_probe=int(settings.rays), rays=sum(r.rays for r in results),
        shadow_rays=sum(r.shadow_rays for r in results), dropped_planes=surfaces.dropped_planes)
    return volume


# A further bounce gathers with half the first bounce's rays per probe, at least 16 and at most
# 128: its light comes from surfaces lit by the whole scene, smoother than the sun's patches, so
# its noise costs less per ray. Measured at Final (then 256 rays) with bounces 'auto' against
# Cycles' 16-bounce GI (one run, a test run beside it): further bounces with 128 rays against 256
# took window_room 6.3% -> 6.4% in 68% of the time, plane_room 9.9% -> 9.8% in 85%; 64 rays gave
# 6.5% and 10.1%, 32 6.8%. Final's 512 first-bounce rays (settings.AUTO_RAYS) so gather 128.
BOUNCE_RAYS_DIVISOR = 2
MOST_BOUNCE_RAYS = 128


def further_bounce_rays(rays: int) -> int:
    """Rays per probe of a further bounce's gather (BOUNCE_RAYS_DIVISOR says why)."""
    return max(16, min(MOST_BOUNCE_RAYS, int(rays) // BOUNCE_RAYS_DIVISOR))


def probe_level(grid, surfaces: visibility.SurfaceData, radiance_sh: np.ndarray) -> LightVolume:
    """A rays-transport volume level: the probes' radiance read with the surfaces' visibility."""
    traced = surfaces.plane_visibility is not None
    return LightVolume(grid, radiance_sh, probe_mask=surfaces.probe_mask, planes=surfaces.planes, lookup="visible",
                       plane_visibility=surfaces.plane_visibility, anchors=surfaces.anchors if traced else None)


def _auto_bounce(count: int, fraction: float, threshold: float, limit: Optional[int], done: str,
                 measure: str = "of the light before it") -> tuple[str, bool]:
    """Bounces 'auto', after bounce `count` (gathered or propagated: `done`) added `fraction` of
    the light before it (`measure` says how it was weighed): the decision's reason, and whether it
    is the last. `limit`: the most bounces, named in the reason when reached (None: the caller
    decides that, as the rays transport does in _tail_settles)."""
    why = f"bounce {count} adds {fraction:.1%} {measure}"
    if fraction < threshold:
        return why + f", under the {threshold:.0%} threshold: the last one {done}", True
    if limit is not None and count == limit:
        why += f"; {limit} is the most the planner bakes (planner.MAX_AUTO_BOUNCES)"
    return why, False


def _tail_settles(why: str, results: list, gain: float, scene, limit: int) -> tuple[str, bool]:
    """Transport 'rays', bounces 'auto', from planner.MAX_AUTO_BOUNCES on: the last bounce when the
    geometric tail has settled (bounce.tail_unsettled under bounce.TAIL_SETTLED_FRACTION of the
    light at the mean probe; `gain` the last bounce's light_gain) or `limit`
    (planner.MOST_AUTO_BOUNCES) is reached."""
    moved = bounce.tail_unsettled(results[-3].radiance_sh, results[-2].radiance_sh, results[-1].radiance_sh, gain,
                                  scene.albedo.max(axis=0))
    why += f"; its tail moves {moved:.1%} of the mean probe's light between the last two ratios (bounce.tail_unsettled)"
    if moved <= bounce.TAIL_SETTLED_FRACTION:
        return why + f", under {bounce.TAIL_SETTLED_FRACTION:.0%}: settled, the last one gathered", True
    if len(results) >= limit:
        return why + f"; {limit} is the most the planner bakes (planner.MOST_AUTO_BOUNCES)", True
    return why + ": one more bounce", False


def light_gain(added: np.ndarray, so_far: np.ndarray) -> float:
    """What a gathered bounce adds to the light before it, as bounces 'auto' weighs it: the mean
    over the probes that hold light of each probe's own fraction (band 0 over the colours, each
    fraction at most 1), not the fraction of the light summed over the volume. Why: a volume
    whose probes mostly lie outside, over sunlit ground whose light dies within a bounce, holds
    most of its light there; measured on the held-out living room (tools.accuracy.held_out), the
    summed fraction of bounce 3 was 1.4%, under the 2% threshold, while the white room's probes
    still gained about a third of theirs each bounce: stopping there left its GI 13.6% too dark,
    and a fourth bounce took it to -3.0% (16.1% -> 9.1% relative RMSE). Probes under 1e-6 of the
    brightest's light (a sealed room's inside) do not count."""
    gained = np.asarray(added, dtype=np.float64)[:, 0].sum(axis=0).reshape(-1)
    before = np.asarray(so_far, dtype=np.float64)[:, 0].sum(axis=0).reshape(-1)
    if before.size == 0 or before.max() <= 0.0:
        return 0.0
    lit = before > 1e-6 * before.max()
    return float(np.mean(np.clip(gained[lit] / before[lit], 0.0, 1.0)))


def _add_tail(total: np.ndarray, before_last: np.ndarray, last: np.ndarray, scene, why: str) -> tuple[list[float], str]:
    """Adds the bounces not baked to `total` (radiance SH9, float64), as the geometric tail of the
    last two (bounce.bounce_tail). Returns its band 0 per colour and the reason with it."""
    baked = _band0_total(total)
    tail, ratio = bounce.bounce_tail(before_last, last, scene.albedo.max(axis=0))
    total += tail
    tail_rgb = _band0_rgb(tail)
    return tail_rgb, (f"{why}; the bounces after it added as their geometric tail (ratio {float(np.mean(ratio)):.2f} of the "
                      f"last two, +{sum(tail_rgb) / max(baked, 1e-300):.1%} of the light)")


def _band0_total(radiance_sh: np.ndarray) -> float:
    """A bounce's light summed over its probes: band 0 (the mean radiance) over colours and cells."""
    return float(np.sum(radiance_sh[:, 0], dtype=np.float64))


def _band0_rgb(radiance_sh: np.ndarray) -> list[float]:
    return _rgb(np.sum(radiance_sh[:, 0].reshape(3, -1), axis=1, dtype=np.float64))


def _bake_cascades(backend, reason, scene, settings, the_plan, plan_seconds, progress, should_cancel, cache) -> LightVolume:
    """Each cascade level (cascade_layout.cascade_grids) baked as a grid of its own, finest first, with
    the same settings otherwise (its shadow map, occlusion and iterations decided for it); the
    finest level's volume carries the coarser ones in `cascades`."""
    volumes = []
    count = len(the_plan.levels)
    for k, grid in enumerate(the_plan.levels):
        level_settings = dataclasses.replace(settings, bounds=(tuple(grid.origin), tuple(grid.upper)), resolution=grid.dims,
                                             cell_size=None, cascades=1, focus_planes=None, cascade_centre=None)

        def level_progress(stage_name: str, fraction: float, k=k) -> None:
            if progress is not None:
                progress(stage_name, (k + fraction) / count)

        volume = _bake_on(backend, reason, scene, level_settings, level_progress, should_cancel, cache, planner.VolumeLayout([grid]))
        volumes.append(volume)
    finest = volumes[0]
    reports = [v.report for v in volumes]
    levels = [LevelReport(grid=r.grid, cells=r.cells, iterations=r.iterations, rsm_size=r.rsm_size, occlusion=r.occlusion,
                          bounces=r.bounces, seconds=r.seconds, reused=r.reused, memory_estimate_bytes=r.memory_estimate_bytes,
                          plan=r.plan) for r in reports]
    report = dataclasses.replace(
        reports[0],
        plan=the_plan.to_json() + [d for d in reports[0].plan if d["decision"] not in ("bounds", "resolution", "cascades")],
        levels=levels,
        cells=sum(r.cells for r in reports),
        seconds={"plan": plan_seconds, "levels": [r.total_seconds for r in reports],
                 "total": plan_seconds + sum(r.total_seconds for r in reports)},
        reused=sorted({stage for r in reports for stage in r.reused}),
        # The levels bake one after another: the peak is the largest level's, plus the finished volumes.
        memory_estimate_bytes=max(r.memory_estimate_bytes for r in reports) + sum(v.intensity_sh.nbytes for v in volumes[:-1]),
    )
    for volume in volumes:
        volume.report = BakeReport()
    finest.report = report
    finest.cascades = volumes[1:]
    return finest


def _more_bounces(backend, scene, grid, settings, first, propagate_bounce, stage, the_plan):
    """Bounces 2.. (bounce.py): each re-injects the previous bounce's light at the surfaces and
    propagates it like the first. With bounces 'auto' a bounce is propagated only while its flux,
    measured at re-injection, is at least bounce_threshold of the flux injected so far.
    Returns (accumulated volume of all bounces, [per bounce: injected W per colour])."""
    wanted = settings.bounces
    limit = planner.MAX_AUTO_BOUNCES if wanted == AUTO else wanted
    per_bounce = [_rgb(first.flux_injected)]
    if limit <= 1:
        the_plan.decide("bounces", 1, "set in the settings", False)
        return first.accumulated, per_bounce
    total = first.accumulated.astype(np.float64)
    source = first.accumulated
    injected_so_far = np.asarray(first.flux_injected, dtype=np.float64)
    reason = f"{limit} (set in the settings)"
    with stage("bounces"):
        samples = bounce.surface_samples(scene, grid)
        while len(per_bounce) < limit:
            again = bounce.reinjection(source, grid, samples)
            fraction = bounce.estimated_extra_fraction(again.flux, injected_so_far)
            if wanted == AUTO and fraction < settings.bounce_threshold:
                reason = (f"bounce {len(per_bounce) + 1} would add {fraction:.1%} of the flux injected so far, under the "
                          f"{settings.bounce_threshold:.0%} threshold: not propagated")
                break
            start = backend.upload_grid(again.intensity_sh)
            try:
                result = propagate_bounce(start, "bounces")
            finally:
                backend.release(start)
            total += result.accumulated
            source = result.accumulated
            injected_so_far = injected_so_far + np.asarray(result.flux_injected, dtype=np.float64)
            per_bounce.append(_rgb(result.flux_injected))
            if wanted == AUTO:
                reason = f"bounce {len(per_bounce)} adds {fraction:.1%} of the flux injected before it"
                if len(per_bounce) == limit:
                    reason += f"; {limit} is the most the planner adds (planner.MAX_AUTO_BOUNCES)"
    the_plan.decide("bounces", len(per_bounce), reason, wanted == AUTO)
    return total.astype(np.float32), per_bounce


def _rgb(values) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float64).reshape(3)]

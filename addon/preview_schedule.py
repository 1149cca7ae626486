"""The live preview's refinement schedule: which bakes auto-update runs after a change, from the
preview settings up to the final ones. It reads the add-on's settings by attribute (scene.lpv, or
any object with its field names) and imports no bpy, so the engine's benchmarks run the add-on's
very schedule (tools.bench.preview_steps); preview.py runs it in Blender."""

from __future__ import annotations

from .engine.settings import AUTO_RAYS, PLANNED

# The add-on's preview settings by default (properties.py's Preview Resolution, Iterations and
# Shadow Map Size).
PREVIEW_DEFAULTS = {"preview_resolution": 16, "preview_iterations": 8, "preview_rsm_size": 256}


def refinement_steps(lpv_settings, transport: str) -> list[dict]:
    """The bakes auto-update runs after a change, in order: the preview settings first, then
    resolution, iterations and shadow map size doubling (each capped at its final value) until the
    last step is exactly scene.lpv's final resolution / iterations / rsm_size. A preview value above
    the final one is capped too, so no step costs more than the final bake.

    Iterations double with the resolution, so every step propagates light about as far (in metres)
    as the one before. With an automatic shadow map size every step has rsm_size 'auto' (the
    planner sizes it to the step's cells; preview_rsm_size is not used). With Use Cell Size the
    final cell count is the planner's: the preview step (cell_size None) is followed by the final
    settings at once.

    Every step before the last bakes PREVIEW_BOUNCES bounce: with Auto Bounces a bake may
    propagate up to 4 (bounce.MAX_AUTO_BOUNCES), which is what made a 32^3 preview of
    cornell_open take 3.2 s on llvmpipe instead of 0.6 s (python -m tools.bench.blender --parts
    preview). The last step is the final bake, bounces included. `transport` is the one the bake
    runs (preview.py asks pipeline.transport_name, which decides 'auto'): the rays transport has
    its own schedule. Returns override dicts for pipeline.bake_scene / Settings fields."""
    if transport == "rays":
        return _rays_refinement_steps(lpv_settings)
    rsm_auto = bool(getattr(lpv_settings, "rsm_size_auto", False))
    final = {"resolution": int(lpv_settings.resolution), "iterations": int(lpv_settings.iterations)}
    current = {
        "resolution": min(int(lpv_settings.preview_resolution), final["resolution"]),
        "iterations": min(int(lpv_settings.preview_iterations), final["iterations"]),
    }
    if not rsm_auto:
        final["rsm_size"] = int(lpv_settings.rsm_size)
        current["rsm_size"] = min(int(lpv_settings.preview_rsm_size), final["rsm_size"])
    extra = {"rsm_size": "auto"} if rsm_auto else {}
    if getattr(lpv_settings, "use_cell_size", False):
        early, last = _bounce_overrides(lpv_settings, 2)
        preview = {**current, "resolution": int(lpv_settings.preview_resolution), "cell_size": None, **extra, **early}
        return [preview, {**final, "cell_size": float(lpv_settings.cell_size), **extra, **last}]
    steps = [dict(current)]
    while current != final:
        current = {key: min(final[key], max(1, 2 * value)) for key, value in current.items()}
        steps.append(dict(current))
    early, last = _bounce_overrides(lpv_settings, len(steps))
    return [{**step, **extra, **early} for step in steps[:-1]] + [{**steps[-1], **extra, **last}]


PREVIEW_BOUNCES = 1
PREVIEW_PROBES, PREVIEW_RAYS = 2000, 32  # the rays transport's first step: 0.1-0.3 s of tracing on two cores


def _rays_refinement_steps(lpv_settings) -> list[dict]:
    """The rays transport's schedule: the probe budget and the rays per probe each doubling from
    PREVIEW_PROBES and PREVIEW_RAYS (capped at the final values) up to the final bake's. Each step
    costs about 4x the one before; the last is exactly the final bake."""
    final = {"probe_budget": int(getattr(lpv_settings, "probe_budget", 0) or PLANNED["probe_budget"]),
             "rays": AUTO_RAYS if getattr(lpv_settings, "rays_auto", True) else int(lpv_settings.rays)}
    steps = [{"probe_budget": min(PREVIEW_PROBES, final["probe_budget"]), "rays": min(PREVIEW_RAYS, final["rays"])}]
    if getattr(lpv_settings, "use_cell_size", False):  # the cell size decides the final grid: preview, then final
        early, last = _bounce_overrides(lpv_settings, 2)
        return [{**steps[0], "cell_size": None, **early}, {"rays": final["rays"], "cell_size": float(lpv_settings.cell_size), **last}]
    while steps[-1] != final:
        steps.append({key: min(final[key], 2 * value) for key, value in steps[-1].items()})
    early, last = _bounce_overrides(lpv_settings, len(steps))
    return [{**step, **early} for step in steps[:-1]] + [{**steps[-1], **last}]


def _bounce_overrides(lpv_settings, step_count: int) -> tuple[dict, dict]:
    """(override for the steps before the last, override for the last): one bounce, then the
    final count, where the final bake may do more than one. The last step names its count too,
    since a step's overrides are applied to the first step's settings (_start_step)."""
    final = "auto" if getattr(lpv_settings, "bounces_auto", False) else int(getattr(lpv_settings, "bounces", 1))
    if final == PREVIEW_BOUNCES or step_count < 2:
        return {}, {}
    return {"bounces": PREVIEW_BOUNCES}, {"bounces": final}

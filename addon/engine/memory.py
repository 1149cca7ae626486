"""How much memory a bake needs, checked before anything is allocated.

Each stage states the bytes it allocates: `memory_bytes(grid, settings, scene, backend)` in rsm,
inject, occlusion, propagate and bounce returns its named buffer terms, from the same shapes and
constants its code uses (P = rsm_size^2 texels per sun, C = cells, K = geometry-volume corners
(nx+1)(ny+1)(nz+1), T = triangles, S = geometry-volume surface samples). `estimate_bake_bytes`
collects them. Stages run one after another, so the bake's peak is the largest stage peak: what the
stage allocates plus what earlier stages hand on to it. The figures are upper estimates of the
numpy temporaries (each term's comment, in its stage, names the arrays it counts);
tests/test_memory_budget.py checks the total against tracemalloc's measured peak.

The budget (Settings.memory_budget_bytes) defaults to the machine's available memory: Linux's
/proc/meminfo `MemAvailable` (free memory plus caches the kernel can drop), else
os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE') (free physical pages), else no check.
The GPU backend's buffers are counted against the same budget (on Mesa llvmpipe, and on integrated
GPUs, they are host memory; on a discrete GPU the figure is a conservative bound)."""

from __future__ import annotations

import os
from typing import Optional

from . import bounce, inject, occlusion, ordinates, probes, propagate, rsm, visibility
from .grid import Grid

# The stages in the order a bake runs them, each with its memory_bytes.
STAGE_MODULES = (rsm, inject, occlusion, propagate, bounce)


class BakeTooLarge(MemoryError, ValueError):
    """The bake would need more memory than the budget allows; raised before anything is allocated.
    A MemoryError (it is one, foreseen) and a ValueError (the settings are what to change)."""


def available_memory_bytes() -> Optional[int]:
    """Memory the bake may use by default: MemAvailable from /proc/meminfo where it exists, else
    free physical pages from os.sysconf, else None (unknown: no check)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # the value is in kB
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def stage_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict[str, dict[str, int]]:
    """Each stage's buffer terms (its memory_bytes), by stage name ('rsm', 'inject', ...)."""
    return {stage.__name__.rpartition(".")[2]: stage.memory_bytes(grid, settings, scene, backend) for stage in STAGE_MODULES}


def estimate_bake_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict:
    """Bytes per buffer of a bake of `scene` on `grid` with `settings`, and "peak", the most held
    at once (what the budget is checked against). backend: 'cpu' (numpy) or 'gpu'."""
    if getattr(settings, "transport", "lpv") == "rays":
        return _rays_estimate(grid, settings, scene, backend)
    if getattr(settings, "transport", "lpv") == "ordinates":
        return _ordinates_estimate(grid, settings, scene, backend)
    stages = stage_bytes(grid, settings, scene, backend)
    out: dict = {}
    for terms in stages.values():
        for name, value in terms.items():
            # A term two stages state (the GPU's fixed-point counters: injection's and the geometry
            # volume's) is their sum.
            out[name] = out.get(name, 0) + value

    def held(*names: str) -> int:
        return sum(out.get(name, 0) for name in names)

    # Stage peaks: what a stage holds at once, including what it receives and passes on.
    rsm_stage = sum(stages["rsm"].values())
    # Injection reads every sun's shadow map; the GPU's fixed-point counters count whole here, the
    # geometry volume's with injection's (an upper bound: injection releases its own first).
    inject_stage = held("rsm_textures", "inject_temporaries", "injected_volume", "fixed_point_counters")
    # The geometry volume's samples are gone before the face transmittance is made from it.
    geometry_stage = held("injected_volume") + (
        held("geometry_triangle_setup", "geometry_volume")
        + max(held("geometry_sample_temporaries"), held("face_transmittance", "face_transmittance_temporaries"))
        if stages["occlusion"]
        else 0
    )
    propagate_stage = held("injected_volume", "face_transmittance") + sum(stages["propagate"].values())
    # Extra bounces run after the first propagation: its result, the transmittance and the samples
    # stay while each bounce is re-injected and propagated like the first.
    bounce_stage = propagate_stage + sum(stages["bounce"].values())
    out["peak"] = int(max(rsm_stage, inject_stage, geometry_stage, propagate_stage, bounce_stage))
    return {k: int(v) for k, v in out.items()}


# The rays transport's stages, in the order a bake runs them (each with its memory_bytes).
RAYS_STAGE_MODULES = (visibility, probes)


def _rays_estimate(grid: Grid, settings, scene, backend: str) -> dict:
    surfaces = visibility.memory_bytes(grid, settings, scene, backend)
    gather = probes.memory_bytes(grid, settings, scene, backend)
    out = {**surfaces, **gather}
    # The surfaces' samples are gone before the gather starts; their results stay.
    surfaces_stage = sum(surfaces.values())
    gather_stage = surfaces["surface_data"] + sum(gather.values())
    out["peak"] = int(max(surfaces_stage, gather_stage))
    return {k: int(v) for k, v in out.items()}


def _ordinates_estimate(grid: Grid, settings, scene, backend: str) -> dict:
    """Transport 'ordinates': the shadow maps and the geometry volume as the 'lpv' transport's,
    the injection and propagation ordinates.memory_bytes states, the surfaces' pieces the lookup
    reads (visibility.py, held from the occlusion stage on), further bounces the samples and
    lookups of bounce.py beside one more source state."""
    shadow_maps = rsm.memory_bytes(grid, settings, scene, backend)
    geometry = occlusion.memory_bytes(grid, settings, scene, backend)
    transport = ordinates.memory_bytes(grid, 6 * settings.ordinate_resolution**2, backend, bool(settings.occlusion))
    bounces = bounce.memory_bytes(grid, settings, scene, backend)
    surfaces = visibility.memory_bytes(grid, settings, scene, backend)  # the lookup's pieces
    out = {**shadow_maps, **geometry, **transport, **bounces, **surfaces}
    rsm_stage = sum(shadow_maps.values())
    # Injection reads the shadow maps back to the host (float32 position, normal, flux and the
    # covered mask: 37 B per texel) and gathers the lit texels' VPLs from them (inject.rsm_vpls:
    # the masks and three float32 (N, 3) copies, ~40 B more) while the source state and its float64
    # sums are built.
    out["vpl_arrays"] = 77 * len(scene.suns) * int(settings.rsm_size) ** 2
    inject_stage = rsm_stage + out["vpl_arrays"] + transport["source"] + transport["inject_temporaries"]
    # The occlusion stage builds the face transmittance, then the surfaces' pieces, beside the source.
    geometry_stage = transport["source"] + sum(geometry.values()) + sum(surfaces.values())
    propagate_keys = ("state", "next_state", "accumulated", "source", "transmittance", "step_temporaries", "report", "readback")
    propagate_stage = sum(transport.get(k, 0) for k in propagate_keys) + surfaces["surface_data"]
    # A further bounce: the bounces' SH9 sum (float64, 216 B per cell) and the previous one's
    # (float32, 108 B) stay while the next source is injected and propagated like the first.
    bounce_stage = propagate_stage + sum(bounces.values()) + transport["inject_temporaries"] + 324 * grid.cell_count if bounces else 0
    out["peak"] = int(max(rsm_stage, inject_stage, geometry_stage, propagate_stage, bounce_stage))
    return {k: int(v) for k, v in out.items()}


def _gb(n: float) -> str:
    if n >= 1e12:
        return f"{n / 1e12:.1f} TB"
    if n >= 1e9:
        return f"{n / 1e9:.1f} GB"
    if n >= 1e6:
        return f"{n / 1e6:.1f} MB"
    return f"{n / 1e3:.1f} kB"


def check_budget(grid: Grid, settings, scene, backend: str = "cpu") -> dict:
    """The estimate, after checking it against the budget; raises BakeTooLarge over budget."""
    estimate = estimate_bake_bytes(grid, settings, scene, backend)
    budget = settings.memory_budget_bytes
    source = "the memory budget"
    if budget is None:
        budget = available_memory_bytes()
        source = "the available memory"
    estimate["budget"] = budget
    if budget is not None and estimate["peak"] > budget:
        nx, ny, nz = grid.dims
        dims = f"{nx}^3" if nx == ny == nz else f"{nx}x{ny}x{nz}"
        raise BakeTooLarge(
            f"the bake needs ~{_gb(estimate['peak'])} (grid {dims}, shadow map {settings.rsm_size}^2 x "
            f"{len(scene.suns)} sun(s), {len(scene.triangles):,} triangles, {backend} backend), "
            f"{source} is {_gb(budget)}: lower the resolution or the shadow map size"
        )
    return estimate

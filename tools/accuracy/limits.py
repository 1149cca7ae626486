"""`python -m tools.accuracy.limits`: what limits the 'rays' transport's light at Final.

Each row swaps one part of the Final preset's bake (one bounce) for a better version and measures
the light on the camera's pixels against one-bounce Cycles, so the part that holds the error back
shows: the baked visibility (read with segments traced from every pixel to its 8 corner probes
instead), the probes' ray noise (8x the rays), the cell size (2x and 4x the probe budget, with
their bake time), and the grid itself (the exact one-bounce irradiance traced at every pixel,
probes.point_irradiance_cpu: what the probes tend to as cells shrink). The last row says how
concentrated the error is: Final with the exact light on the tenth of the pixels where the two
differ most (an oracle: no bake can know which those are; it bounds what refining the grid
locally could give). The rows after it refine it with what a bake does know: the engine's refined
level (refine.py: probes twice as fine in REFINE_SHARE of the dual cells holding surfaces, those
where REFINE_MIN_PIECES or more surface pieces meet first, then those whose corner probes differ
most), without and with its ring; and two emulations of such a level without its seams, Final
with a whole finer bake read in the same cells, with the probes a sparse level over them would
trace (emulated_sparse_level). Scenes: the sample scenes and held-out scenes that miss a target, with the
bounds the other tools give them. Writes the rows to --output as JSON and a table beside it.

    .venv/bin/python -m tools.accuracy.limits [--scenes atrium,living_room] [--output docs/accuracy/limits.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from addon.engine import Settings, bake, lookup, refine
from addon.engine.probes import point_irradiance_cpu
from addon.engine.rays import CpuRayTracer
from addon.engine.refine import REFINE_MIN_PIECES, REFINE_SHARE, pieces_per_dual_cell, refinement_flags
from addon.engine.settings import PRESETS
from addon.engine.visibility import CORNER_BITS, dual_cell, dual_centre, dual_dims
from sample_scenes import procedural
from sample_scenes.held_out import HELD_OUT

from . import held_out
from .metrics import percent
from .reference import add_reference_arguments, cached_reference, machine

REPO_ROOT = Path(__file__).resolve().parents[2]
EXACT_RAYS = 1024  # per pixel: as many as the reference's samples per render
ORACLE_SHARE = 0.10  # of the pixels
# The finer bakes: 2x, 4x and 16x Final's probe budget; the emulated sparse levels read the 4x and
# 16x ones (cells about 2x and 4x finer).
FINER_BUDGETS = (2, 4, 16)


def traced_corner_visibility(scene, grid, points, normals) -> np.ndarray:
    """float (N, 8): 1 where the segment from each point (moved off its surface by 1e-4 cell) to
    the centre of each corner probe of its dual cell (clamped to the grid as the lookup clamps
    them) is free of triangles (Embree), corners in the lookup's order (visibility.CORNER_BITS)."""
    p = np.asarray(points, dtype=np.float64)
    h = grid.cell_size
    start = p + np.asarray(normals, dtype=np.float64) * (1e-4 * h)
    cells = np.minimum(dual_cell(grid, p)[:, None, :] + CORNER_BITS[None], np.asarray(grid.dims) - 1)
    segment = (np.asarray(grid.origin) + (cells + 0.5) * h - start[:, None, :]).reshape(-1, 3)
    length = np.linalg.norm(segment, axis=1)
    direction = segment / np.maximum(length, 1e-30)[:, None]
    origins = np.repeat(start, 8, axis=0)
    with CpuRayTracer.shared(scene.triangles) as tracer:
        blocked = tracer.occluded(origins.astype(np.float32), direction.astype(np.float32), length.astype(np.float32))
    return (~blocked).reshape(-1, 8).astype(np.float64)


def emulated_sparse_level(coarse, fine, points, flagged) -> tuple[np.ndarray, int]:
    """What a sparse finer level over the coarse level's `flagged` dual cells (bool (dz, dy, dx))
    would read and trace, emulated with a whole finer bake `fine`: (bool (N,): the points whose
    coarse dual cell is flagged, which read the finer level; the probes it needs: the traced
    probes of `fine` at the corners of its dual cells whose centres lie in a flagged cell, faces
    between flagged and unflagged cells included)."""
    cell = dual_cell(coarse.grid, points)
    reads_fine = flagged[cell[:, 2], cell[:, 1], cell[:, 0]]
    fd = dual_dims(fine.grid)
    x, y, z = np.meshgrid(np.arange(fd[0]), np.arange(fd[1]), np.arange(fd[2]), indexing="ij")
    fine_cells = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    under = dual_cell(coarse.grid, dual_centre(fine.grid, fine_cells))
    inside = fine_cells[flagged[under[:, 2], under[:, 1], under[:, 0]]]
    corners = np.minimum(inside[:, None, :] + CORNER_BITS[None], np.asarray(fine.grid.dims) - 1).reshape(-1, 3)
    nx, ny = fine.grid.dims[0], fine.grid.dims[1]
    probes = np.unique(corners[:, 0] + nx * (corners[:, 1] + ny * corners[:, 2]))
    return reads_fine, int(np.count_nonzero(fine.probe_mask.reshape(-1)[probes]))


def _settings(name: str, **override) -> Settings:
    values = {**PRESETS["final"], "bounces": 1, "backend": "cpu", **override}
    if name in HELD_OUT:  # as tools.accuracy.held_out bakes them: the planner's bounds
        return Settings(**{**values, "bounds": None, "bounds_rule": "lit"})
    return Settings(**{**values, "bounds": procedural.load(name).bounds})


def rows_for(name: str, width: int, height: int, samples: int, cache: Path) -> list[dict]:
    blend = held_out.blend_of(name) if name in HELD_OUT else REPO_ROOT / "sample_scenes" / f"{name}.blend"
    reference = cached_reference(blend, width, height, samples, cache)
    scene = procedural.load(name).scene
    points, normals = reference.position[reference.surface], reference.normal[reference.surface]
    rows = []

    def row(label: str, estimate: np.ndarray, seconds: float, what: str) -> None:
        result = reference.compare(estimate)
        rows.append({"scene": name, "setting": label, "seconds": seconds, "what": what, **result.as_dict()})
        print(f"{name:12s} {label:34s} {seconds:6.1f} s  {result.summary()}", flush=True)

    final = bake(scene, _settings(name))
    if final.cascades:
        raise ValueError(f"{name}: Final baked {len(final.levels)} levels; the traced-visibility row reads one")
    final_light = final.irradiance(points, normals)
    row("final", final_light, final.stats["seconds"]["total"], "the Final preset")
    started = time.perf_counter()
    seen = traced_corner_visibility(scene, final.grid, points, normals)
    traced = lookup.volume_irradiance_cpu(final, points, normals, corner_visibility=seen)
    row("final, traced visibility", traced, final.stats["seconds"]["total"] + time.perf_counter() - started,
        "Final's probes, each pixel's corner probes weighed by traced segments")
    rays = 8 * final.stats["rays_per_probe"]
    more_rays = bake(scene, _settings(name, rays=rays))
    row(f"final, {rays} rays", more_rays.irradiance(points, normals), more_rays.stats["seconds"]["total"], "8x the rays per probe")
    finer = {}
    for factor in FINER_BUDGETS:
        budget = factor * PRESETS["final"]["probe_budget"]
        level = bake(scene, _settings(name, probe_budget=budget))
        finer[factor] = (level, level.irradiance(points, normals))
        row(f"final, {budget:,} probes", finer[factor][1], level.stats["seconds"]["total"],
            f"{factor}x the probe budget ({level.stats['probes']:,} probes, cells {level.grid.cell_size:.3g} m against "
            f"{final.grid.cell_size:.3g} m)")
    started = time.perf_counter()
    exact = point_irradiance_cpu(scene, points, normals, rays=EXACT_RAYS)
    row("exact at the pixels", exact, time.perf_counter() - started, f"{EXACT_RAYS} rays from every pixel, no grid")
    gap = np.abs(final_light - exact).sum(axis=1)
    worst = np.argsort(-gap, kind="stable")[: int(ORACLE_SHARE * len(gap))]
    mixed = final_light.copy()
    mixed[worst] = exact[worst]
    row(f"final, exact on the worst {ORACLE_SHARE:.0%}", mixed, float("nan"),
        "an oracle: the exact light where Final is farthest from it")
    for ring in (False, True):
        started = time.perf_counter()
        level = refine.refine(scene, final, final.stats["rays_per_probe"], ring=ring)
        seconds = time.perf_counter() - started
        light = refine.refined_irradiance_cpu(final, level, points, normals)
        reads = level.read_by(final.grid, points)
        row(f"final + refined level{', ring' if ring else ''}", light, final.stats["seconds"]["total"] + seconds,
            f"refine.refine{' (ring=True)' if ring else ''}: {np.count_nonzero(level.refined)} dual cells refined, {reads.mean():.0%} of the "
            f"pixels read cells of {level.grid.cell_size:.3g} m; {level.traced:,} probes traced ({level.traced / final.stats['probes']:.2f}x "
            f"Final's), {level.interpolated:,} interpolated; {seconds:.1f} s of it")
    pieces = pieces_per_dual_cell(final)
    flagged = refinement_flags(final)
    meeting = np.count_nonzero(pieces >= REFINE_MIN_PIECES) / np.count_nonzero(pieces)
    for factor in FINER_BUDGETS[1:]:
        level, light = finer[factor]
        reads_fine, probes = emulated_sparse_level(final, level, points, flagged)
        row(f"final + {factor}x-budget cells on {REFINE_SHARE:.0%}", np.where(reads_fine[:, None], light, final_light), float("nan"),
            f"emulated sparse level on {REFINE_SHARE:.0%} of the dual cells holding surfaces ({meeting:.0%} have >= "
            f"{REFINE_MIN_PIECES} pieces): {reads_fine.mean():.0%} of the pixels read cells of {level.grid.cell_size:.3g} m; the "
            f"level's own probes: {probes:,} ({probes / final.stats['probes']:.2f}x Final's {final.stats['probes']:,})")
    return rows


def table(rows: list[dict], run: dict) -> str:
    lines = [
        "# What limits the light at Final",
        "",
        f"`python -m tools.accuracy.limits` (rows: [limits.json](limits.json)); one bounce against one-bounce Cycles ({run['width']}x"
        f"{run['height']}, 2 x {run['samples']} samples), surface pixels of the camera's view; seconds of the engine's stages on "
        f"{run['machine']} ({run['seconds']} s in all). Each row changes one thing of the Final preset's bake.",
        "",
        "| scene | setting | seconds | rel. RMSE | noise out | bias | image error | what changed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        seconds = f"{r['seconds']:.1f}" if r["seconds"] == r["seconds"] else "-"
        lines.append(f"| {r['scene']} | {r['setting']} | {seconds} | {percent(r['rrmse'])} | {percent(r['rrmse_noise_corrected'])} | "
                     f"{percent(r['bias'], True)} | {percent(r['image_rrmse'])} | {r['what']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_reference_arguments(parser, ("atrium", "living_room"))
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy" / "limits.json")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    rows = []
    for name in args.scenes.split(","):
        rows += rows_for(name, args.width, args.height, args.samples, args.cache)
    run = {"seconds": round(time.perf_counter() - started), "machine": machine(), "width": args.width, "height": args.height,
           "samples": args.samples}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"run": run, "rows": rows}, indent=1))
    args.output.with_suffix(".md").write_text(table(rows, run))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

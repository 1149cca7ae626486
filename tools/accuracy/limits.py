"""`python -m tools.accuracy.limits`: what limits the 'rays' transport's light at Final.

Each row swaps one part of the Final preset's bake (one bounce) for a better version and measures
the light on the camera's pixels against one-bounce Cycles, so the part that holds the error back
shows: the baked visibility (read with segments traced from every pixel to its 8 corner probes
instead), the probes' ray noise (8x the rays), the cell size (2x and 4x the probe budget, with
their bake time), and the grid itself (the exact one-bounce irradiance traced at every pixel,
probes.point_irradiance_cpu: what the probes tend to as cells shrink). The last row says how
concentrated the error is: Final with the exact light on the tenth of the pixels where the two
differ most (an oracle: no bake can know which those are; it bounds what refining the grid
locally could give). Scenes: the sample scenes and held-out scenes that miss a target, with the
bounds the other tools give them. Writes the rows to --output as JSON and a table beside it.

    .venv/bin/python -m tools.accuracy.limits [--scenes atrium,living_room] [--output docs/accuracy/limits.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from addon.engine import Settings, bake, lookup
from addon.engine.probes import point_irradiance_cpu
from addon.engine.rays import CpuRayTracer
from addon.engine.settings import PRESETS
from addon.engine.visibility import CORNER_BITS, dual_cell
from sample_scenes import procedural
from sample_scenes.held_out import HELD_OUT

from . import held_out
from .metrics import percent
from .reference import add_reference_arguments, cached_reference, machine

REPO_ROOT = Path(__file__).resolve().parents[2]
EXACT_RAYS = 1024  # per pixel: as many as the reference's samples per render
ORACLE_SHARE = 0.10  # of the pixels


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
    for factor in (2, 4):
        budget = factor * PRESETS["final"]["probe_budget"]
        finer = bake(scene, _settings(name, probe_budget=budget))
        row(f"final, {budget:,} probes", finer.irradiance(points, normals), finer.stats["seconds"]["total"],
            f"{factor}x the probe budget (cells {finer.grid.cell_size:.3g} m against {final.grid.cell_size:.3g} m)")
    started = time.perf_counter()
    exact = point_irradiance_cpu(scene, points, normals, rays=EXACT_RAYS)
    row("exact at the pixels", exact, time.perf_counter() - started, f"{EXACT_RAYS} rays from every pixel, no grid")
    gap = np.abs(final_light - exact).sum(axis=1)
    worst = np.argsort(-gap, kind="stable")[: int(ORACLE_SHARE * len(gap))]
    mixed = final_light.copy()
    mixed[worst] = exact[worst]
    row(f"final, exact on the worst {ORACLE_SHARE:.0%}", mixed, float("nan"),
        "an oracle: the exact light where Final is farthest from it")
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

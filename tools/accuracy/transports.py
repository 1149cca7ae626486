"""`python -m tools.accuracy.transports`: the propagating transports against Cycles, by angular
and spatial resolution.

For every sample scene, one bounce against the one-bounce Cycles reference: the classic 'lpv'
kernel and the direction-preserving 'ordinates' transport with n = 2, 4, 6 directions per cube-face
edge (24, 96, 216 directions per cell), each at 16^3, 32^3 and 64^3 cells (the longest side),
shadow map 1024^2, propagation stopped when 1% of the flux is still to come (at most 4 x the
resolution steps: light crosses the grid's diagonal). Each row: relative RMSE, bias, shaded image
error, bake seconds (engine stages, numpy), the propagation's seconds and the memory estimate
(memory.estimate_bake_bytes' peak, what the budget is checked against). The accuracy/memory curve
that settings.DEFAULT_ORDINATE_RESOLUTION is chosen from.

    .venv/bin/python -m tools.accuracy.transports [--scenes a,b] [--resolutions 16,32,64] [--output docs/accuracy/transports.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from addon.engine import Settings, bake, memory
from addon.engine.grid import grid_for
from sample_scenes import procedural

from .__main__ import SCENES
from .reference import add_reference_arguments, cached_reference, machine

REPO_ROOT = Path(__file__).resolve().parents[2]
VARIANTS = (("classic", {"transport": "lpv"}), *((f"ordinates n={n}", {"transport": "ordinates", "ordinate_resolution": n}) for n in (2, 4, 6)))
# Above this memory estimate a row is skipped (and says so): 2 cores, 24 GB here.
MAX_BYTES = 6e9


def rows_for(name: str, resolutions, width: int, height: int, samples: int, cache: Path) -> list[dict]:
    reference = cached_reference(REPO_ROOT / "sample_scenes" / f"{name}.blend", width, height, samples, cache)
    sample = procedural.load(name)
    rows = []
    for label, variant in VARIANTS:
        for resolution in resolutions:
            settings = Settings(bounds=sample.bounds, backend="cpu", resolution=resolution, iterations=4 * resolution, rsm_size=1024,
                                converge_fraction=0.01, bounces=1, **variant)
            estimate = memory.estimate_bake_bytes(grid_for(sample.scene.bounds(), sample.bounds, resolution), settings, sample.scene)["peak"]
            if estimate > MAX_BYTES:
                print(f"{name:13s} {label:15s} {resolution:3d}^3: skipped, needs {estimate / 1e9:.1f} GB", flush=True)
                continue
            started = time.perf_counter()
            volume = bake(sample.scene, settings)
            wall = time.perf_counter() - started
            result = reference.compare(volume)
            stats = volume.stats
            row = {"scene": name, "variant": label, "resolution": resolution, "seconds": stats["seconds"]["total"], "wall_seconds": wall,
                   "propagate_seconds": stats["seconds"].get("propagate", 0.0), "iterations": stats["iterations"],
                   "memory_bytes": stats["memory_estimate_bytes"], **result.as_dict()}
            rows.append(row)
            print(f"{name:13s} {label:15s} {resolution:3d}^3 {row['seconds']:6.1f} s ({row['iterations']} steps, "
                  f"{row['memory_bytes'] / 1e6:5.0f} MB)  {result.summary()}", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_reference_arguments(parser, SCENES)
    parser.add_argument("--resolutions", default="16,32,64")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy" / "transports.json")
    args = parser.parse_args(argv)
    resolutions = [int(r) for r in args.resolutions.split(",")]
    started = time.perf_counter()
    rows = []
    for name in args.scenes.split(","):
        rows += rows_for(name, resolutions, args.width, args.height, args.samples, args.cache)
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.with_suffix(".partial.json").write_text(json.dumps(rows, indent=1))
    run = {"width": args.width, "height": args.height, "samples": args.samples, "seconds": round(time.perf_counter() - started),
           "machine": machine()}
    args.output.write_text(json.dumps({"run": run, "rows": rows}, indent=1))
    args.output.with_suffix(".partial.json").unlink(missing_ok=True)
    args.output.with_suffix(".md").write_text(table(rows, run))
    return 0


def table(rows: list[dict], run: dict) -> str:
    lines = ["# The propagating transports against Cycles", "",
             "`python -m tools.accuracy.transports` (rows: [transports.json](transports.json)): one bounce against one-bounce Cycles "
             f"({run['width']}x{run['height']}, 2 x {run['samples']} samples), surface pixels of the camera's view; the classic "
             "kernel and the direction-preserving transport with 6 n^2 directions per cell; bake seconds of the engine's stages "
             f"(numpy) and the memory estimate, on {run['machine']} ({run['seconds']} s in all). The sealed room's exact answer is "
             "0: its rows give the mean irradiance inside (W/m^2) in the error column.", "",
             "| scene | transport | cells | bake s | propagate s | steps | memory | rel. RMSE | bias | image error |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sealed = r["scene"] == "sealed_room"
        error = f"{r['mean_estimate']:.2g} W/m^2" if sealed else f"{100 * r['rrmse']:.1f}%"
        bias = "" if sealed else f"{100 * r['bias']:+.1f}%"
        lines.append(f"| {r['scene']} | {r['variant']} | {r['resolution']}^3 | {r['seconds']:.1f} | {r['propagate_seconds']:.1f} | "
                     f"{r['iterations']} | {r['memory_bytes'] / 1e6:.0f} MB | {error} | {bias} | {100 * r['image_rrmse']:.1f}% |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())

"""`python -m tools.accuracy.presets`: the presets of the 'rays' transport (settings.PRESETS) and
the classic 'lpv' transport's Final, against the Cycles references of tools.accuracy, on every
sample scene (its default: the six of tools.accuracy SCENES, three of which no setting was
chosen on). One line per scene and setting: relative RMSE of the indirect light (and with the
reference's own noise taken out), bias, shaded-image error next to the image without indirect
light, bake seconds (engine stages, numpy/Embree backend). Writes the rows to --output as JSON
and a table beside it (presets.md).

    .venv/bin/python -m tools.accuracy.presets [--scenes a,b] [--output docs/accuracy/presets.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from addon.engine import Settings, bake
from addon.engine.settings import PRESETS
from sample_scenes import procedural

from .__main__ import SCENES
from .planner_check import LPV_FINAL
from .reference import add_reference_arguments, cached_reference

REPO_ROOT = Path(__file__).resolve().parents[2]



def rows_for(name: str, width: int, height: int, samples: int, cache: Path, backend: str) -> list[dict]:
    sample = procedural.load(name)
    reference = cached_reference(REPO_ROOT / "sample_scenes" / f"{name}.blend", width, height, samples, cache)
    rows = []
    for label, preset in [*((p, PRESETS[p]) for p in ("preview", "balanced", "final")), ("classic final", LPV_FINAL)]:
        volume = bake(sample.scene, Settings(bounds=sample.bounds, backend=backend, **{**preset, "bounces": 1}))
        result = reference.compare(volume)
        rows.append({"scene": name, "setting": label, "transport": preset["transport"], "seconds": volume.stats["seconds"]["total"],
                     "rrmse": result.rrmse, "rrmse_noise_corrected": result.rrmse_noise_corrected, "bias": result.bias,
                     "image_rrmse": result.image_rrmse, "image_rrmse_no_indirect": result.image_rrmse_no_indirect,
                     "mean_estimate": result.mean_estimate, "mean_reference": result.mean_reference})
        print(f"{name:13s} {label:14s} {rows[-1]['seconds']:6.1f} s  {result.summary()}", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_reference_arguments(parser, SCENES)
    parser.add_argument("--backend", choices=("cpu", "gpu", "auto"), default="cpu")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy" / "presets.json")
    args = parser.parse_args(argv)
    rows = []
    for name in args.scenes.split(","):
        rows += rows_for(name, args.width, args.height, args.samples, args.cache, args.backend)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(rows, indent=1))
    args.output.with_suffix(".md").write_text(table(rows))
    return 0


def table(rows: list[dict]) -> str:
    lines = ["# The presets against Cycles", "",
             "`python -m tools.accuracy.presets` (rows: [presets.json](presets.json)); one bounce against one-bounce Cycles "
             "(240x180, 2 x 1024 samples), surface pixels of the camera's view; bake seconds of the engine's stages on 2 CPU "
             "cores (Embree for the rays, numpy for the classic LPV). The sealed room's exact answer is 0: its row gives the "
             "mean irradiance inside (W/m^2) against the reference's (Cycles' own noise).", "",
             "| scene | setting | bake s | rel. RMSE | noise out | bias | image error | no indirect | mean bake / ref (W/m^2) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['setting']} | {r['seconds']:.1f} | {100 * r['rrmse']:.1f}% | "
                     f"{100 * r['rrmse_noise_corrected']:.1f}% | {100 * r['bias']:+.1f}% | {100 * r['image_rrmse']:.1f}% | "
                     f"{100 * r['image_rrmse_no_indirect']:.1f}% | {r['mean_estimate']:.4g} / {r['mean_reference']:.4g} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())

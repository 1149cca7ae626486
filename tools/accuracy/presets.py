"""`python -m tools.accuracy.presets`: the presets of the 'rays' transport (settings.PRESETS) and
the classic 'lpv' transport's Final, against the Cycles references of tools.accuracy, on every
sample scene (its default: the six of tools.accuracy SCENES, three of which no setting was
chosen on). One line per scene and setting: relative RMSE of the indirect light (and with the
reference's own noise taken out), bias, shaded-image error next to the image without indirect
light, bake seconds (engine stages, numpy/Embree backend). Writes the rows to --output as JSON.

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

from . import metrics
from .__main__ import SCENES
from .reference import cached_reference

REPO_ROOT = Path(__file__).resolve().parents[2]

# The classic scheme's Final as it was before the rays transport (its measured best fixed bake).
CLASSIC_FINAL = {"transport": "lpv", "resolution": 16, "iterations": 32, "rsm_size": 1024}


def rows_for(name: str, width: int, height: int, samples: int, cache: Path, backend: str) -> list[dict]:
    sample = procedural.load(name)
    reference = cached_reference(REPO_ROOT / "sample_scenes" / f"{name}.blend", width, height, samples, cache)
    m = reference.surface
    rows = []
    for label, preset in [*((p, PRESETS[p]) for p in ("preview", "balanced", "final")), ("classic final", CLASSIC_FINAL)]:
        volume = bake(sample.scene, Settings(bounds=sample.bounds, backend=backend, bounces=1, **preset))
        estimate = volume.irradiance(reference.position[m], reference.normal[m])
        result = metrics.compare(estimate, reference.indirect_irradiance[m], reference.direct_irradiance[m],
                                 reference.diffuse_color[m], reference.indirect_noise_irradiance[m])
        rows.append({"scene": name, "setting": label, "transport": preset["transport"], "seconds": volume.stats["seconds"],
                     "rrmse": result.rrmse, "rrmse_noise_corrected": result.rrmse_noise_corrected, "bias": result.bias,
                     "image_rrmse": result.image_rrmse, "image_rrmse_no_indirect": result.image_rrmse_no_indirect,
                     "mean_estimate": result.mean_estimate, "mean_reference": result.mean_reference})
        r = rows[-1]
        print(f"{name:13s} {label:14s} {r['seconds']:6.1f} s  rRMSE {100 * r['rrmse']:5.1f}% "
              f"(noise out {100 * r['rrmse_noise_corrected']:5.1f}%)  bias {100 * r['bias']:+6.1f}%  "
              f"image {100 * r['image_rrmse']:4.1f}% (no indirect {100 * r['image_rrmse_no_indirect']:4.1f}%)", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--width", type=int, default=240)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument("--samples", type=int, default=1024)
    parser.add_argument("--backend", choices=("cpu", "gpu", "auto"), default="cpu")
    parser.add_argument("--cache", type=Path, default=REPO_ROOT / "out" / "accuracy_cache")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy" / "presets.json")
    args = parser.parse_args(argv)
    rows = []
    for name in args.scenes.split(","):
        rows += rows_for(name, args.width, args.height, args.samples, args.cache, args.backend)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

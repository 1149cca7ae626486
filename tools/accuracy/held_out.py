"""`python -m tools.accuracy.held_out`: the presets on scenes no setting was chosen on.

The presets are points of the sample scenes' measured front (tools.accuracy.presets); this bakes
them, one bounce against one-bounce Cycles and with bounces 'auto' against Cycles' diffuse GI
(reference.MULTI_BOUNCE bounces), on sample_scenes/held_out.py's scenes, whose .blend files it
builds under out/held_out/ (tools.build_sample_blends) for the references. The bounds are the
planner's (bounds rule 'lit', the add-on's default), not the scene's box: what an artist who
picks a preset gets. (With the living room's own box, the room and 0.5 m, the terrace the camera
sees through the door lies outside the volume and reads the light of its edge probes by the
sunlit outer wall: 18x Cycles' there, 91% error over the view; see accuracy.md.) Writes the rows to
--output as JSON, a table beside it (held_out.md) and each scene's image strip (reference | bake
| relative error) of the Final preset, one bounce.

    .venv/bin/python -m tools.accuracy.held_out [--scenes living_room] [--presets preview,final]
        [--override '{"rays": 512}'] [--output docs/accuracy/held_out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from addon.engine import Settings, bake
from addon.engine.settings import PRESETS
from sample_scenes import procedural
from sample_scenes.held_out import HELD_OUT

from . import report
from .metrics import percent
from .reference import MULTI_BOUNCE, cached_reference, machine

REPO_ROOT = Path(__file__).resolve().parents[2]
BLENDS = REPO_ROOT / "out" / "held_out"


def blend_of(name: str) -> Path:
    """The scene's .blend under out/held_out/, built (in a Blender process of its own) when missing
    or older than the scene's code."""
    path = BLENDS / f"{name}.blend"
    source = REPO_ROOT / "sample_scenes" / "held_out.py"
    if not path.exists() or path.stat().st_mtime < source.stat().st_mtime:
        subprocess.run([sys.executable, "-m", "tools.build_sample_blends", "--output-dir", str(BLENDS), "--scene", name],
                       cwd=REPO_ROOT, check=True)
    return path


def _row(scene: str, preset: str, versus: str, volume, result) -> dict:
    seconds = volume.stats["seconds"]["total"]
    print(f"{scene:12s} {preset:10s} bounces {volume.stats['bounces']} vs {versus:10s} {seconds:6.1f} s  {result.summary()}", flush=True)
    return {"scene": scene, "setting": preset, "versus": versus, "seconds": seconds, "bounces_baked": volume.stats["bounces"],
            "grid": volume.stats["grid"]["dims"], **result.as_dict()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=",".join(HELD_OUT))
    parser.add_argument("--presets", default=",".join(PRESETS))
    parser.add_argument("--override", type=json.loads, default={}, help="settings over every preset (JSON)")
    parser.add_argument("--width", type=int, default=240)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument("--samples", type=int, default=1024)
    parser.add_argument("--cache", type=Path, default=REPO_ROOT / "out" / "accuracy_cache")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy" / "held_out.json")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.scenes.split(","):
        blend = blend_of(name)
        one = cached_reference(blend, args.width, args.height, args.samples, args.cache)
        several = cached_reference(blend, args.width, args.height, args.samples, args.cache, diffuse_bounces=MULTI_BOUNCE)
        sample = procedural.load(name)
        for preset in args.presets.split(","):
            values = {**PRESETS[preset], **args.override}
            values = {**values, "bounds": None, "bounds_rule": "lit", "backend": "cpu"}
            volume = bake(sample.scene, Settings(**{**values, "bounces": 1}))
            rows.append(_row(name, preset, "1 bounce", volume, one.compare(volume)))
            if preset == "final":
                image = np.zeros(one.surface.shape + (3,))
                image[one.surface] = volume.irradiance(one.position[one.surface], one.normal[one.surface])
                report.image_strip(one.indirect_irradiance, image, one.surface, f"{name}: final preset, one bounce",
                                   args.output.parent / f"{name}_strip.png")
            volume = bake(sample.scene, Settings(**values))
            rows.append(_row(name, preset, f"{MULTI_BOUNCE} bounces", volume, several.compare(volume)))
    run = {"seconds": round(time.perf_counter() - started), "override": args.override,
           "machine": machine(), "width": args.width, "height": args.height,
           "samples": args.samples}
    args.output.write_text(json.dumps({"run": run, "rows": rows}, indent=1))
    args.output.with_suffix(".md").write_text(table(rows, run))
    return 0


def table(rows: list[dict], run: dict) -> str:
    override = f", with {json.dumps(run['override'])} over every preset" if run["override"] else ""
    lines = ["# The presets on held-out scenes", "",
             "`python -m tools.accuracy.held_out` (rows: [held_out.json](held_out.json)): scenes of `sample_scenes/held_out.py`, on "
             f"which no setting was chosen, with the planner's bounds (rule 'lit'); each preset{override} with one bounce against "
             "one-bounce Cycles and with its own "
             f"bounces against Cycles' diffuse GI ({MULTI_BOUNCE} bounces), {run['width']}x{run['height']}, 2 x {run['samples']} "
             f"samples, surface pixels of the camera's view; bake seconds of the engine's stages on {run['machine']} "
             f"({run['seconds']} s in all).", "",
             "| scene | preset | bounces baked | against | bake s | rel. RMSE | noise out | bias | image error | no indirect |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['setting']} | {r['bounces_baked']} | {r['versus']} | {r['seconds']:.1f} | {percent(r['rrmse'])} | "
                     f"{percent(r['rrmse_noise_corrected'])} | {percent(r['bias'], True)} | {percent(r['image_rrmse'])} | "
                     f"{percent(r['image_rrmse_no_indirect'])} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())

"""`python -m tools.accuracy.convergence`: the rays transport's error as its cells shrink, on
every sample scene, with one bounce and with bounces 'auto'.

For each scene: bakes at 16^3, 32^3 and 64^3 cells (Settings.resolution along the longest side of
the scene's bounds, Final's rays per probe), one bounce against the one-bounce Cycles reference
and bounces 'auto' against Cycles' diffuse GI (reference.MULTI_BOUNCE bounces), on the camera's
surface pixels. The tests check the one-bounce fall against the exact per-point answer on three
scenes (tests/test_rays_transport.py: CI time); this measures all six against Cycles, bounces
included. Writes the rows to --output as JSON and a table beside it (convergence.md).

    .venv/bin/python -m tools.accuracy.convergence [--scenes a,b] [--output docs/accuracy/convergence.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from addon.engine import Settings, bake
from addon.engine.settings import AUTO_RAYS
from sample_scenes import procedural

from .__main__ import SCENES
from .metrics import percent
from .reference import MULTI_BOUNCE, add_reference_arguments, cached_reference, machine

REPO_ROOT = Path(__file__).resolve().parents[2]
RESOLUTIONS = (16, 32, 64)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_reference_arguments(parser, SCENES)
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy" / "convergence.json")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    rows = []
    for name in args.scenes.split(","):
        blend = REPO_ROOT / "sample_scenes" / f"{name}.blend"
        references = {1: cached_reference(blend, args.width, args.height, args.samples, args.cache),
                      "auto": cached_reference(blend, args.width, args.height, args.samples, args.cache, diffuse_bounces=MULTI_BOUNCE)}
        sample = procedural.load(name)
        for bounces, reference in references.items():
            for resolution in RESOLUTIONS:
                volume = bake(sample.scene, Settings(transport="rays", resolution=resolution, bounds=sample.bounds, rays=AUTO_RAYS,
                                                     bounces=bounces, backend="cpu"))
                result = reference.compare(volume)
                seconds = volume.stats["seconds"]["total"]
                versus = "1 bounce" if bounces == 1 else f"{MULTI_BOUNCE} bounces"
                print(f"{name:13s} {resolution}^3 bounces {bounces} ({volume.stats['bounces']}) vs {versus:10s} {seconds:6.1f} s  "
                      f"{result.summary()}", flush=True)
                rows.append({"scene": name, "resolution": resolution, "bounces": bounces, "bounces_baked": volume.stats["bounces"],
                             "versus": versus, "seconds": seconds, "dims": volume.stats["grid"]["dims"], **result.as_dict()})
    run = {"width": args.width, "height": args.height, "samples": args.samples, "rays": AUTO_RAYS,
           "seconds": round(time.perf_counter() - started), "machine": machine()}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"run": run, "rows": rows}, indent=1))
    args.output.with_suffix(".md").write_text(table(rows, run))
    return 0


def table(rows: list[dict], run: dict) -> str:
    lines = ["# Error against cell count", "",
             "`python -m tools.accuracy.convergence` (rows: [convergence.json](convergence.json)): the rays transport at 16³, 32³ "
             f"and 64³ cells ({run['rays']} rays per probe), one bounce against one-bounce Cycles and bounces auto against Cycles "
             f"with {MULTI_BOUNCE} bounces, {run['width']}x{run['height']}, 2 x {run['samples']} samples, surface pixels of the "
             f"camera's view; bake seconds on {run['machine']} ({run['seconds']} s in all). The sealed room's exact answer is 0: "
             "its rows give the mean irradiance baked inside.", "",
             "| scene | against | 16³ | 32³ | 64³ | falls at each step | bake s (16³ / 32³ / 64³) |", "|---|---|---|---|---|---|---|"]
    keys = sorted({(r["scene"], r["versus"]) for r in rows}, key=lambda k: ([r["scene"] for r in rows].index(k[0]), k[1]))
    for scene, versus in keys:
        series = sorted((r for r in rows if r["scene"] == scene and r["versus"] == versus), key=lambda r: r["resolution"])
        if all(r["mean_reference"] < 1e-6 for r in series):  # no light to converge to: the light that leaked in
            cells = [f"mean {r['mean_estimate']:.2g} W/m²" for r in series]
            falls = "exactly dark" if all(r["mean_estimate"] == 0.0 for r in series) else ""
        else:
            cells = [f"{percent(r['rrmse'])} ({percent(r['bias'], True)})" for r in series]
            falls = "yes" if all(a["rrmse"] > b["rrmse"] for a, b in zip(series, series[1:])) else "no"
        seconds = " / ".join(f"{r['seconds']:.1f}" for r in series)
        lines.append(f"| {scene} | {versus} | {' | '.join(cells)} | {falls} | {seconds} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())

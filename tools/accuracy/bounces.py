"""`python -m tools.accuracy.bounces`: bakes of several bounces against Cycles' diffuse GI.

For every sample scene: the Cycles reference with reference.MULTI_BOUNCE diffuse bounces (the
light an artist compares with: Cycles' own diffuse GI, not the one bounce the other tools'
references hold) and the one-bounce reference beside it, then

- the rays transport's Final preset with 1, 2 and 4 bounces and with bounces 'auto', each against
  the multi-bounce reference (relative RMSE, bias, shaded image error, bake seconds of the engine's
  stages), the one-bounce bake also against the one-bounce reference;
- EEVEE's volume probe (eevee_peer), which bakes several bounces and has no one-bounce setting, so
  it is compared with the multi-bounce reference only (the fair row), measured in the same run.

Writes the rows to --output as JSON and a table beside it (bounces.md).

    .venv/bin/python -m tools.accuracy.bounces [--scenes a,b] [--no-eevee] [--output docs/accuracy/bounces.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from addon.engine import Settings, bake
from addon.engine.settings import PRESETS
from sample_scenes import procedural

from . import eevee_peer, metrics
from .__main__ import SCENES
from .metrics import percent
from .reference import MULTI_BOUNCE, add_reference_arguments, cached_reference, machine

REPO_ROOT = Path(__file__).resolve().parents[2]
BOUNCE_COUNTS = (1, 2, 4, "auto")


def _row(scene: str, label: str, versus: str, seconds: float, result: metrics.Metrics, **extra) -> dict:
    row = {"scene": scene, "setting": label, "versus": versus, "seconds": seconds, **result.as_dict(), **extra}
    print(f"{scene:13s} {label:26s} vs {versus:9s} {seconds:6.1f} s  {result.summary()}", flush=True)
    return row


def rows_for(name: str, width: int, height: int, samples: int, cache: Path, backend: str, eevee: bool) -> list[dict]:
    blend = REPO_ROOT / "sample_scenes" / f"{name}.blend"
    one = cached_reference(blend, width, height, samples, cache)
    several = cached_reference(blend, width, height, samples, cache, diffuse_bounces=MULTI_BOUNCE)
    multi = f"{MULTI_BOUNCE} bounces"
    sample = procedural.load(name)
    rows = []
    for bounces in BOUNCE_COUNTS:
        volume = bake(sample.scene, Settings(bounds=sample.bounds, backend=backend, **{**PRESETS["final"], "bounces": bounces}))
        stats = volume.stats
        label = f"final, bounces {bounces}" + (f" ({stats['bounces']})" if bounces == "auto" else "")
        extra = {"bounces": bounces, "bounces_baked": stats["bounces"], "stage_seconds": stats["seconds"],
                 "bounce_flux": stats["bounce_flux"]}
        seconds = stats["seconds"]["total"]
        if bounces == 1:
            rows.append(_row(name, label, "1 bounce", seconds, one.compare(volume), **extra))
        rows.append(_row(name, label, multi, seconds, several.compare(volume), **extra))
    if eevee:
        rows += _eevee_rows(name, blend, width, height, several)
    rows.append({"scene": name, "setting": "references", "versus": "", "seconds": several.render_seconds,
                 "reference_seconds": {"1 bounce": one.render_seconds, multi: several.render_seconds},
                 "mean_one_bounce": float(one.indirect_irradiance[one.surface].mean()),
                 "mean_multi_bounce": float(several.indirect_irradiance[several.surface].mean())})
    return rows


def _eevee_rows(name: str, blend: Path, width: int, height: int, several) -> list[dict]:
    """EEVEE's volume probe (eevee_peer, in a process of its own) against the multi-bounce
    reference: its bake propagates several bounces and cannot bake one."""
    result = eevee_peer.measure_in_subprocess(blend, width, height)
    if isinstance(result, str):
        print(f"{name}: EEVEE volume probe not measured: {result}", flush=True)
        return []
    resolution = "x".join(str(int(v)) for v in result["resolution"])
    estimate = result["irradiance"][several.surface].astype(np.float64)
    return [_row(name, f"EEVEE volume probe {resolution}", f"{MULTI_BOUNCE} bounces", float(result["bake_seconds"]),
                 several.compare(estimate), render_seconds=float(result["render_seconds"]))]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_reference_arguments(parser, SCENES)
    parser.add_argument("--backend", choices=("cpu", "gpu", "auto"), default="cpu")
    parser.add_argument("--no-eevee", action="store_true", help="skip EEVEE's volume probe")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy" / "bounces.json")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    rows = []
    for name in args.scenes.split(","):
        rows += rows_for(name, args.width, args.height, args.samples, args.cache, args.backend, not args.no_eevee)
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.with_suffix(".partial.json").write_text(json.dumps(rows, indent=1))
    run = {"width": args.width, "height": args.height, "samples": args.samples, "multi_bounce": MULTI_BOUNCE,
           "seconds": round(time.perf_counter() - started), "machine": machine()}
    args.output.write_text(json.dumps({"run": run, "rows": rows}, indent=1))
    args.output.with_suffix(".partial.json").unlink(missing_ok=True)
    args.output.with_suffix(".md").write_text(table(rows, run))
    return 0


def table(rows: list[dict], run: dict) -> str:
    multi = f"{run['multi_bounce']} bounces"
    lines = ["# Several bounces against Cycles' diffuse GI", "",
             f"`python -m tools.accuracy.bounces` (rows: [bounces.json](bounces.json)): Cycles with {multi} (max and diffuse "
             f"bounces {run['multi_bounce']}, {run['width']}x{run['height']}, 2 x {run['samples']} samples) and the one-bounce "
             "reference; the rays transport's Final preset with the bounces in the row, and EEVEE's volume probe (which bakes "
             "several bounces and cannot bake one), all measured in the same run on "
             f"{run['machine']} ({run['seconds']} s in all). Bake seconds: the engine's stages (numpy/Embree), EEVEE: its "
             "probe bake (a software GL here, shader compilation included). The sealed room's exact answer is 0: its rows give "
             "the mean irradiance baked inside.", "",
             "| scene | setting | bounces baked | against | bake s | rel. RMSE | noise out | bias | image error | no indirect |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["setting"] == "references":
            continue
        if r["mean_reference"] < 1e-6 * max(r["mean_estimate"], 1e-300) or r["mean_reference"] < 1e-6:
            # No light in the reference (the sealed room: exact answer 0): the mean light baked in.
            lines.append(f"| {r['scene']} | {r['setting']} | {r.get('bounces_baked', '')} | {r['versus']} | {r['seconds']:.1f} | "
                         f"mean {r['mean_estimate']:.2g} W/m² (Cycles' noise: {r['mean_reference']:.2g}) | | | | |")
            continue
        lines.append(f"| {r['scene']} | {r['setting']} | {r.get('bounces_baked', '')} | {r['versus']} | {r['seconds']:.1f} | "
                     f"{percent(r['rrmse'])} | {percent(r['rrmse_noise_corrected'])} | {percent(r['bias'], True)} | {percent(r['image_rrmse'])} | "
                     f"{percent(r['image_rrmse_no_indirect'])} |")
    lines += ["", "The references: mean indirect irradiance over the surface pixels (W/m²), and Cycles' render seconds "
              "(both seeds).", "", f"| scene | 1 bounce | {multi} | ratio | render s, 1 bounce | render s, {multi} |",
              "|---|---|---|---|---|---|"]
    for r in rows:
        if r["setting"] != "references":
            continue
        one, several = r["mean_one_bounce"], r["mean_multi_bounce"]
        ratio = f"{several / one:.2f}" if one > 0 else "n/a"
        seconds = r["reference_seconds"]
        lines.append(f"| {r['scene']} | {one:.4g} | {several:.4g} | {ratio} | {seconds['1 bounce']:.0f} | {seconds[multi]:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())

"""`python -m tools.accuracy.curves`: the README's accuracy curves from the committed rows.

Left: one bounce against one-bounce Cycles, error against bake time, one curve per transport:
the rays transport's presets (accuracy/presets.json), the classic LPV kernel and the
direction-preserving transport with 24, 96 and 216 directions per cell at 16^3, 32^3, 64^3
(accuracy/transports.json). Right: the rays transport's Final with 1, 2, 4 and 'auto' bounces
against Cycles with 16 diffuse bounces, one curve per scene, and EEVEE's volume probe
(accuracy/bounces.json). Each error is the relative RMSE of the indirect irradiance over the
camera's surface pixels; the left panel averages it over the scenes that have light inside
(the sealed room's exact answer is 0).

    .venv/bin/python -m tools.accuracy.curves [--output docs/images/curves.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]
ACCURACY = REPO_ROOT / "docs" / "accuracy"
SKIP = {"sealed_room"}  # no light inside: relative errors are undefined


def _mean_by(rows, key_fields, value_fields):
    groups: dict = {}
    for r in rows:
        if r["scene"] in SKIP:
            continue
        groups.setdefault(tuple(r[k] for k in key_fields), []).append(r)
    return {k: {f: float(np.mean([r[f] for r in v])) for f in value_fields} | {"scenes": len(v)} for k, v in groups.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "images" / "curves.png")
    args = parser.parse_args(argv)
    presets = json.loads((ACCURACY / "presets.json").read_text())
    transports = json.loads((ACCURACY / "transports.json").read_text())["rows"]
    bounces = json.loads((ACCURACY / "bounces.json").read_text())

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    rays = _mean_by([r for r in presets if r["transport"] == "rays"], ("setting",), ("seconds", "rrmse"))
    order = [k for k in (("preview",), ("balanced",), ("final",)) if k in rays]
    left.plot([rays[k]["seconds"] for k in order], [100 * rays[k]["rrmse"] for k in order], "o-", label="rays (presets)")
    for k in order:
        left.annotate(k[0], (rays[k]["seconds"], 100 * rays[k]["rrmse"]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    by_variant = _mean_by(transports, ("variant", "resolution"), ("seconds", "rrmse"))
    scenes_all = {r["scene"] for r in transports} - SKIP
    for variant in sorted({k[0] for k in by_variant}, key=lambda v: (v != "classic", v)):
        # Only resolutions every scene has (a skipped row would bias the mean).
        keys = sorted((k for k in by_variant if k[0] == variant and by_variant[k]["scenes"] == len(scenes_all)), key=lambda k: k[1])
        label = "classic LPV" if variant == "classic" else f"LPV, {6 * int(variant.split('=')[1]) ** 2} directions"
        left.plot([by_variant[k]["seconds"] for k in keys], [100 * by_variant[k]["rrmse"] for k in keys], "s--" if variant == "classic" else "^-",
                  label=label)
        for k in keys:
            left.annotate(f"{k[1]}³", (by_variant[k]["seconds"], 100 * by_variant[k]["rrmse"]), textcoords="offset points",
                          xytext=(3, -10), fontsize=7)
    left.set_xscale("log")
    left.set_xlabel("bake seconds (engine, 2 CPU cores)")
    left.set_ylabel("relative RMSE of the indirect light (%)")
    left.set_title(f"One bounce vs Cycles, mean of {len(scenes_all)} scenes", fontsize=10)
    left.grid(True, which="both", alpha=0.3)
    left.legend(fontsize=8)

    rows = bounces["rows"]
    multi = f"{bounces['run']['multi_bounce']} bounces"
    counts = ["1", "2", "4", "auto"]
    for scene in sorted({r["scene"] for r in rows} - SKIP):
        mine = {str(r["bounces"]): r for r in rows if r["scene"] == scene and r["versus"] == multi and "bounces" in r}
        xs = [c for c in counts if c in mine]
        right.plot(range(len(xs)), [100 * mine[c]["rrmse"] for c in xs], "o-", label=scene)
        eevee = [r for r in rows if r["scene"] == scene and r["setting"].startswith("EEVEE")]
        if eevee:
            right.plot([len(counts)], [100 * eevee[0]["rrmse"]], "x", color=right.lines[-1].get_color())
    right.set_xticks(range(len(counts) + 1), [f"{c}" for c in counts] + ["EEVEE\nprobe"])
    right.set_xlabel("bounces baked (rays transport, Final)")
    right.set_ylabel("relative RMSE of the indirect light (%)")
    right.set_title(f"Against Cycles with {multi}", fontsize=10)
    right.set_yscale("log")
    right.set_yticks([5, 10, 20, 40, 70], ["5", "10", "20", "40", "70"])
    right.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    right.grid(True, which="both", alpha=0.3)
    right.legend(fontsize=8)
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=110)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

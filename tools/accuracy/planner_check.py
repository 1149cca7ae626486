"""The bake planner against the fixed maximum-quality bake, on the sample scenes (no bpy here).

The engine issue's test: "the planner's bake reaches the error of a fixed maximum-quality bake
(within 1 percentage point of relative RMSE) in a fraction of its time". The fixed bake is the
'lpv' transport's Final (LPV_FINAL: 16 cells, 32 steps, a 1024^2 shadow map, occlusion on,
one bounce) over the scene's own bounds (its "LPV Bounds" empty; finer grids measured worse,
docs/accuracy/accuracy.md). The Cycles references hold ONE diffuse bounce, so the planner rows that
are compared bake one bounce too. Rows per scene:

- final: the fixed bake;
- planner: settings.PLANNED over the scene's bounds, bounces 1: the planner decides the shadow map
  size, occlusion and the iterations (the cap and when propagation stops); this is the row that is
  held to the 1-point target;
- planner, own bounds: settings.PLANNED, bounces 1, the bounds decided by the planner (rule 'lit'):
  its grid is not the scene's, so its error differs for that reason too;
- planner, bounces auto: settings.PLANNED with bounces 'auto', for information only (the bounces
  it adds and their flux); its error against a one-bounce reference is not a fair comparison;
- diagnosis: the planner over the scene's bounds with one of its decisions replaced by Final's
  (shadow map 1024^2; occlusion on; every one of 32 steps), then two of them, and Final with the
  planner's bounds, so that a miss can be put on the decision that causes it; with the camera's
  frustum given, the planner's own bounds limited to the camera (the add-on's Limit to Camera);
- numpy: final and planner on the numpy backend, where the main rows run on the GPU backend.

Seconds are the bake's own total (stats['seconds']['total'], which includes the planner's 'plan'
stage), the median of `repeats` bakes after one warm-up bake of each row, the rows' bakes
interleaved (round robin) so that a change in the machine's load falls on all rows alike.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from addon.engine import SceneData, Settings, bake
from addon.engine.bake import STAGES
from addon.engine.settings import PLANNED
from tools.accuracy.sweep import Row, ScenePixels

# What this check measures is the 'lpv' transport's planner (shadow map, occlusion, iterations): its
# Final (the classic scheme's best fixed bake measured) and the planner's settings on that transport.
# The 'rays' transport's presets are measured by presets.py.
LPV_FINAL = {"transport": "lpv", "resolution": 16, "iterations": 32, "rsm_size": 1024}
LPV_PLANNED = {**PLANNED, "transport": "lpv", "probe_budget": None}

TARGET_PP = 1.0  # the issue's "within 1 percentage point of relative RMSE"
FAMILY_MAIN, FAMILY_DIAGNOSIS, FAMILY_NUMPY = "planner check", "diagnosis", "numpy backend"


@dataclass(frozen=True)
class Variant:
    key: str
    family: str
    label: str
    settings: Settings
    one_bounce: bool = True  # compared fairly against the one-bounce reference


def final_settings(bounds, backend: str) -> Settings:
    return Settings(**LPV_FINAL, occlusion=True, bounds=bounds, backend=backend)


def planner_settings(bounds, backend: str, **overrides) -> Settings:
    values = {**LPV_PLANNED, "bounds": bounds, "bounces": 1, "backend": backend}
    values.update(overrides)
    return Settings(**values)


def variants(bounds, backend: str = "gpu", numpy_rows: Optional[bool] = None, focus_planes=None) -> list[Variant]:
    """The rows of one scene (module docstring); numpy rows where the main backend is not numpy
    (numpy_rows=None) or as asked; with `focus_planes` (the camera's frustum) a row of the
    planner's own bounds limited to the camera, as the add-on's Limit to Camera bakes."""
    final_iterations = LPV_FINAL["iterations"]
    final_rsm = LPV_FINAL["rsm_size"]
    out = [
        Variant("final", FAMILY_MAIN, "final (fixed): 16 cells, 32 it, RSM 1024², occlusion, scene bounds",
                final_settings(bounds, backend)),
        Variant("planner", FAMILY_MAIN, "planner, scene bounds, 1 bounce", planner_settings(bounds, backend)),
        Variant("planner_own_bounds", FAMILY_MAIN, "planner, its own bounds ('lit'), 1 bounce",
                planner_settings(None, backend)),
        Variant("planner_bounces_auto", FAMILY_MAIN, "planner, its own bounds, bounces auto",
                Settings(**{**LPV_PLANNED, "bounces": "auto", "backend": backend}), one_bounce=False),
        Variant("planner_rsm_final", FAMILY_DIAGNOSIS, f"planner, scene bounds, RSM {final_rsm}² (Final's)",
                planner_settings(bounds, backend, rsm_size=final_rsm)),
        Variant("planner_occlusion_on", FAMILY_DIAGNOSIS, "planner, scene bounds, occlusion on (Final's)",
                planner_settings(bounds, backend, occlusion=True)),
        Variant("planner_all_steps", FAMILY_DIAGNOSIS,
                f"planner, scene bounds, every one of {final_iterations} steps (Final's; converge_fraction 0)",
                planner_settings(bounds, backend, converge_fraction=0.0, iterations=final_iterations)),
        Variant("planner_occlusion_rsm", FAMILY_DIAGNOSIS, f"planner, scene bounds, occlusion on and RSM {final_rsm}²",
                planner_settings(bounds, backend, occlusion=True, rsm_size=final_rsm)),
        Variant("planner_occlusion_steps", FAMILY_DIAGNOSIS, f"planner, scene bounds, occlusion on and all {final_iterations} steps",
                planner_settings(bounds, backend, occlusion=True, converge_fraction=0.0, iterations=final_iterations)),
        Variant("planner_rsm_steps", FAMILY_DIAGNOSIS, f"planner, scene bounds, RSM {final_rsm}² and all {final_iterations} steps",
                planner_settings(bounds, backend, rsm_size=final_rsm, converge_fraction=0.0, iterations=final_iterations)),
        Variant("final_planner_bounds", FAMILY_DIAGNOSIS, "final, the planner's bounds ('lit')",
                Settings(**LPV_FINAL, occlusion=True, bounds=None, bounds_rule="lit", backend=backend)),
    ]
    if focus_planes is not None:
        out.append(Variant("planner_own_bounds_camera", FAMILY_DIAGNOSIS,
                           "planner, its own bounds ('lit') limited to the camera (Limit to Camera), 1 bounce",
                           planner_settings(None, backend, focus_planes=focus_planes)))
    if (numpy_rows if numpy_rows is not None else backend != "cpu"):
        out += [Variant("final_numpy", FAMILY_NUMPY, "final (fixed), numpy", final_settings(bounds, "cpu")),
                Variant("planner_numpy", FAMILY_NUMPY, "planner, scene bounds, 1 bounce, numpy", planner_settings(bounds, "cpu"))]
    return out


def measure_scene(scene_name: str, scene: SceneData, bounds, pixels: ScenePixels, backend: str = "gpu",
                  repeats: int = 5, numpy_rows: Optional[bool] = None, focus_planes=None,
                  log: Callable[[str], None] = lambda message: None) -> list[Row]:
    """Bake every variant: one warm-up bake each, then `repeats` rounds of one bake each; the row
    holds the median seconds (total and per stage) and the error of the last bake."""
    chosen = variants(bounds, backend, numpy_rows, focus_planes)
    runs: dict[str, list[dict]] = {v.key: [] for v in chosen}
    last = {}
    for v in chosen:
        last[v.key] = bake(scene, v.settings)  # warm-up: shader compilation, first allocations
    for _ in range(max(1, repeats)):
        for v in chosen:
            volume = bake(scene, v.settings)
            if volume.stats.get("reused"):
                raise RuntimeError(f"{v.key}: the bake reused cached stages {volume.stats['reused']}: its time is not a bake's")
            runs[v.key].append(dict(volume.stats["seconds"]))
            last[v.key] = volume
    rows = []
    for v in chosen:
        volume = last[v.key]
        stats = volume.stats
        estimate = volume.irradiance(pixels.position, pixels.normal).astype(np.float64)
        totals = [run["total"] for run in runs[v.key]]
        stage_seconds = {stage: statistics.median(run.get(stage, 0.0) for run in runs[v.key]) for stage in STAGES}
        flux = [float(np.sum(b)) for b in stats.get("bounce_flux", [])]
        settings = {
            "key": v.key,
            "one_bounce": v.one_bounce,
            "requested": {k: _jsonable(val) for k, val in dataclasses.asdict(v.settings).items()
                          if k not in ("memory_budget_bytes", "focus_planes")},
            "backend": stats["backend"],
            "device": stats.get("device"),
            "dims": list(stats["grid"]["dims"]),
            "cell_size": stats["grid"].get("cell_size"),
            "cells": stats["cells"],
            "rsm_size": stats["rsm_size"],
            "occlusion": bool(stats["occlusion"]),
            "iterations": stats["iterations"],
            "iterations_cap": stats["iterations_cap"],
            "bounces": stats["bounces"],
            "bounce_flux": flux,
            "extra_bounce_fraction": (sum(flux[1:]) / flux[0]) if flux and flux[0] > 0 else 0.0,
            "plan": stats["plan"],
            "repeats": len(totals),
            "seconds_runs": totals,
        }
        row = Row(scene_name, "lpv", v.family, v.label, statistics.median(totals), stage_seconds, settings,
                  pixels.compare(estimate))
        rows.append(row)
        m = row.metrics
        log(f"{v.key}: {row.seconds:.3f} s (median of {len(totals)}), {stats['iterations']} it, RSM {stats['rsm_size']}², "
            f"occlusion {'on' if stats['occlusion'] else 'off'}, {stats['bounces']} bounce(s): rel. RMSE {100 * m.rrmse:.2f}%, "
            f"bias {100 * m.bias:+.1f}%, image {100 * m.image_rrmse:.2f}%")
    return rows


# --- the comparison ------------------------------------------------------------------------------


def _row(rows: list[Row], scene: str, key: str) -> Optional[Row]:
    return next((r for r in rows if r.scene == scene and r.settings.get("key") == key), None)


def compare(row: Row, final: Row) -> dict:
    diff_pp = 100.0 * (row.metrics.rrmse - final.metrics.rrmse)
    ratio = row.seconds / final.seconds if final.seconds > 0 else math.inf
    return {"diff_pp": diff_pp, "time_ratio": ratio, "error_met": diff_pp <= TARGET_PP, "time_met": ratio < 1.0,
            "met": diff_pp <= TARGET_PP and ratio < 1.0}


def summary(rows: list[Row], planner_key: str = "planner", final_key: str = "final") -> list[dict]:
    """Per scene: the planner row against the final row (rRMSE difference in points, time ratio)."""
    out = []
    for scene in dict.fromkeys(r.scene for r in rows):
        final, planner = _row(rows, scene, final_key), _row(rows, scene, planner_key)
        if final is None or planner is None:
            continue
        out.append({"scene": scene, "final_rrmse": final.metrics.rrmse, "planner_rrmse": planner.metrics.rrmse,
                    "final_seconds": final.seconds, "planner_seconds": planner.seconds, **compare(planner, final)})
    return out


def summary_table(entries: list[dict], planner_name: str = "planner") -> str:
    lines = [f"| scene | final rRMSE | {planner_name} rRMSE | diff pp | final s | {planner_name} s | time ratio | met? |",
             "|---|---|---|---|---|---|---|---|"]
    for e in entries:
        lines.append(f"| {e['scene']} | {_pct(e['final_rrmse'])} | {_pct(e['planner_rrmse'])} | {e['diff_pp']:+.2f} | "
                     f"{e['final_seconds']:.3f} | {e['planner_seconds']:.3f} | {e['time_ratio']:.2f} | {_met(e)} |")
    return "\n".join(lines) + "\n"


def _met(e: dict) -> str:
    if e["met"]:
        return "yes"
    why = []
    if not e["error_met"]:
        why.append(f"error {e['diff_pp']:+.1f} pp > {TARGET_PP:g}")
    if not e["time_met"]:
        why.append("not faster")
    return "no (" + ", ".join(why) + ")"


SINGLE = {"planner_rsm_final": "the shadow map size", "planner_occlusion_on": "occlusion",
          "planner_all_steps": "the iterations (stopping early)"}
PAIRS = {"planner_occlusion_rsm": "occlusion and the shadow map size", "planner_occlusion_steps": "occlusion and the iterations",
         "planner_rsm_steps": "the shadow map size and the iterations"}


def diagnosis(rows: list[Row], scene: str) -> list[str]:
    """Lines that put the planner's miss (if any) on the decisions whose replacement by Final's
    closes the gap: one at a time, then two."""
    final, planner = _row(rows, scene, "final"), _row(rows, scene, "planner")
    if final is None or planner is None:
        return []
    gap = 100.0 * (planner.metrics.rrmse - final.metrics.rrmse)
    if gap <= TARGET_PP:
        return [f"The planner is within {TARGET_PP:g} point of Final ({gap:+.2f} pp)."]
    lines = [f"The planner ({_describe(planner)}) misses by {gap:+.2f} pp. With its decisions replaced by Final's:", ""]
    tried = []
    for table in (SINGLE, PAIRS):
        for key, name in table.items():
            r = _row(rows, scene, key)
            if r is None:
                continue
            d = 100.0 * (r.metrics.rrmse - final.metrics.rrmse)
            same = _describe(r) == _describe(planner)
            tried.append((key, name, r, d, same))
            lines.append(f"- {name} as Final's ({_describe(r)}"
                         + (", the planner's decisions already" if same else "")
                         + f"): rel. RMSE {_pct(r.metrics.rrmse)}, {d:+.2f} pp from Final "
                         f"({'within' if d <= TARGET_PP else 'over'} {TARGET_PP:g} pp), {r.seconds:.3f} s, "
                         f"{r.seconds / final.seconds:.2f} of Final's time")
    singles = [t for t in tried if t[0] in SINGLE and not t[4]]
    if singles:
        key, name, best, d, _ = min(singles, key=lambda t: t[2].metrics.rrmse)
        closed = 100.0 * (planner.metrics.rrmse - best.metrics.rrmse)
        lines += ["", f"The decision that causes most of the miss: {name} (Final's closes {closed:.2f} of the {gap:.2f} points)."]
        meeting = [t for t in tried if t[3] <= TARGET_PP and not t[4]]
        if d > TARGET_PP and meeting:
            key, name, r, d2, _ = min(meeting, key=lambda t: (t[0] in PAIRS, t[2].seconds))
            lines.append(f"Within {TARGET_PP:g} pp only with {name} as Final's: {d2:+.2f} pp at {r.seconds / final.seconds:.2f} "
                         "of Final's time.")
    return lines


def _describe(row: Row) -> str:
    s = row.settings
    return f"RSM {s['rsm_size']}², occlusion {'on' if s['occlusion'] else 'off'}, {s['iterations']} steps"


# --- the report ----------------------------------------------------------------------------------


def _pct(value: float) -> str:
    return "inf" if not math.isfinite(value) else f"{100.0 * value:.2f}%"


def _value(value) -> str:
    if isinstance(value, list) and len(value) == 2 and all(isinstance(v, list) and len(v) == 3 for v in value):
        return ", ".join(f"{a} {lo:.3g}..{hi:.3g}" for a, lo, hi in zip("xyz", value[0], value[1]))
    if isinstance(value, list):
        return "×".join(str(v) for v in value)
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)


def scene_table(rows: list[Row], scene: str) -> str:
    scene_rows = [r for r in rows if r.scene == scene]
    final = _row(rows, scene, "final")
    final_numpy = _row(rows, scene, "final_numpy")
    m0 = scene_rows[0].metrics
    stages = [s for s in STAGES if any(r.stage_seconds.get(s, 0.0) > 0.0 for r in scene_rows)]
    lines = [f"### {scene}", "",
             f"Reference noise (relative RMSE of Cycles' own noise): {_pct(m0.reference_noise_rrmse)}; image error with no "
             f"indirect light at all: {_pct(m0.image_rrmse_no_indirect)}.", "",
             "| row | grid | RSM | occlusion | iterations run (cap) | bounces | bake s | " + " | ".join(stages)
             + " | rel. RMSE | bias | image rel. RMSE | vs final | time / final |",
             "|---|---|---|---|---|---|---|" + "---|" * len(stages) + "---|---|---|---|---|"]
    for r in scene_rows:
        s, m = r.settings, r.metrics
        base = final_numpy if s["backend"] == "cpu" and final_numpy is not None else final
        if base is not None and r is not base and s["one_bounce"]:
            c = compare(r, base)
            versus, ratio = f"{c['diff_pp']:+.2f} pp", f"{c['time_ratio']:.2f}"
        elif base is not None and r is not base:
            versus, ratio = "not comparable (several bounces)", f"{r.seconds / base.seconds:.2f}"
        else:
            versus, ratio = "—", "—"
        bounces = str(s["bounces"]) + (f" (+{100 * s['extra_bounce_fraction']:.1f}% flux)" if s["bounces"] > 1 else "")
        lines.append(f"| {r.label} | {_value(s['dims'])} ({s['cell_size']:.3g} m) | {s['rsm_size']}² | {_value(s['occlusion'])} | "
                     f"{s['iterations']} ({s['iterations_cap']}) | {bounces} | {r.seconds:.3f} | "
                     + " | ".join(f"{r.stage_seconds.get(st, 0.0):.3f}" for st in stages)
                     + f" | {_pct(m.rrmse)} | {100 * m.bias:+.1f}% | {_pct(m.image_rrmse)} | {versus} | {ratio} |")
    lines += ["", f"The planner's decisions ({scene}):", "", "| decision | " + " | ".join(
        _row(rows, scene, k).label for k in ("planner", "planner_own_bounds", "planner_bounces_auto") if _row(rows, scene, k)) + " |"]
    planner_rows = [_row(rows, scene, k) for k in ("planner", "planner_own_bounds", "planner_bounces_auto")]
    planner_rows = [r for r in planner_rows if r is not None]
    lines.append("|---|" + "---|" * len(planner_rows))
    names = list(dict.fromkeys(d["decision"] for r in planner_rows for d in r.settings["plan"]))
    for name in names:
        cells = []
        for r in planner_rows:
            d = next((d for d in r.settings["plan"] if d["decision"] == name), None)
            cells.append("—" if d is None else f"**{_value(d['value'])}**: {d['reason']}" + ("" if d["automatic"] else " (not automatic)"))
        lines.append(f"| {name} | " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    lines += ["", *diagnosis(rows, scene), ""]
    return "\n".join(lines)


def write(rows: list[Row], run_info: dict, output: Path) -> tuple[Path, Path]:
    """planner.md and planner.json in `output`; returns their paths."""
    import json

    main = summary(rows)
    own = summary(rows, planner_key="planner_own_bounds")
    numpy_summary = summary(rows, planner_key="planner_numpy", final_key="final_numpy")
    scenes = list(dict.fromkeys(r.scene for r in rows))
    met = [e["scene"] for e in main if e["met"]]
    header = [
        "# The bake planner against the fixed maximum-quality bake", "",
        f"`{run_info['command']}` on {run_info['machine']}, {run_info['seconds']} s; Cycles references "
        f"{run_info['width']}x{run_info['height']} px, 2 x {run_info['samples']} spp, one diffuse bounce "
        "(`tools/accuracy/reference.py`). The code and what each row is: `tools/accuracy/planner_check.py`.", "",
        "The target (engine issue): the planner's bake reaches the error of the fixed maximum-quality bake, the Final "
        f"preset (16 cells, 32 steps, RSM 1024², occlusion on, 1 bounce, the scene's bounds), within {TARGET_PP:g} "
        "percentage point of relative RMSE, in a fraction of its time. The planner row bakes `settings.PLANNED` over the "
        "scene's bounds with bounces 1 (the references hold one bounce): it decides the shadow map size, occlusion and the "
        "iterations. Seconds: the bake's total (`stats['seconds']['total']`, the planner's own `plan` stage included), the "
        f"median of {run_info['repeats']} bakes after a warm-up bake, rows interleaved. Errors over the surface pixels "
        "(`tools/accuracy/metrics.py`).", "",
        f"## Summary ({run_info['backend_name']})", "",
        summary_table(main),
        f"Met on {len(met)} of {len(main)} scenes" + (f" ({', '.join(met)})" if met else "") + ". "
        "diff pp: planner minus Final, in percentage points of relative RMSE (negative: the planner is closer to Cycles); "
        "time ratio: planner seconds / Final seconds; met: diff at most "
        f"{TARGET_PP:g} pp and ratio under 1.", "",
        "With the planner's own bounds (rule 'lit'; its grid is not the scene's, so its error differs for that reason too):", "",
        summary_table(own, "planner (own bounds)"),
    ]
    if numpy_summary:
        header += ["The same comparison on the numpy backend:", "", summary_table(numpy_summary)]
    header += ["The row 'planner as the add-on bakes it' adds bounces (bounces 'auto'): it is listed for its decision and "
               "the extra flux, but a bake of several bounces against a one-bounce reference is not a fair comparison of "
               "error; its 'vs final' is left out.", "",
               "## Per scene", ""]
    body = "\n".join(scene_table(rows, scene) for scene in scenes)
    output.mkdir(parents=True, exist_ok=True)
    md, js = output / "planner.md", output / "planner.json"
    md.write_text("\n".join(header) + "\n" + body)
    js.write_text(json.dumps({"run": run_info, "target_pp": TARGET_PP, "summary": main, "summary_own_bounds": own,
                              "summary_numpy": numpy_summary, "rows": [r.to_json() for r in rows]}, indent=1))
    return md, js


def _jsonable(value):
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value


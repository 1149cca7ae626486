"""What the sweep writes: a CSV of every row, a markdown table, the error-versus-time plot with the
Pareto front marked, and an image strip per scene (reference | LPV | relative error)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on the machines that run the sweep
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.accuracy import metrics  # noqa: E402
from tools.accuracy.sweep import Row, cycles_seconds_to_reach  # noqa: E402


def write_csv(rows: list[Row], path: Path) -> None:
    flat = [r.flat() for r in rows]
    columns = []
    for row in flat:
        columns += [k for k in row if k not in columns]
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in flat:
            writer.writerow({k: _csv_value(v) for k, v in row.items()})


def _csv_value(value):
    return f"{value:.6g}" if isinstance(value, float) else value


def _pct(value: float) -> str:
    return "inf" if not math.isfinite(value) else f"{100.0 * value:.1f}%"


def _seconds(value: float) -> str:
    if not math.isfinite(value):
        return "—"
    return f"{value:.3f}" if value < 10 else f"{value:.1f}"


def markdown_table(rows: list[Row], scene: str) -> str:
    """One scene's rows: LPV points (with the Cycles time for the same error), then the peers."""
    scene_rows = [r for r in rows if r.scene == scene and r.metrics is not None]
    if not scene_rows:
        return f"### {scene}\n\nno rows\n"
    first = scene_rows[0].metrics
    lines = [
        f"### {scene}",
        "",
        f"Reference noise (relative RMSE of Cycles' own noise): {_pct(first.reference_noise_rrmse)}; "
        f"image error with no indirect light at all: {_pct(first.image_rrmse_no_indirect)}.",
        "",
        "| method | settings | bake s | stages (s) | rel. RMSE | bias | p95 rel. | image rel. RMSE | Cycles s for same error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in scene_rows:
        m = r.metrics
        stages = ", ".join(f"{name} {_seconds(value)}" for name, value in r.stage_seconds.items()) if r.stage_seconds else ""
        same_error = _seconds(cycles_seconds_to_reach(rows_of(rows, scene), m.rrmse)) if r.method == "lpv" else ""
        rrmse = _pct(m.rrmse) + (" (≈ noise)" if m.within_noise else "")
        if m.mean_reference == 0.0:  # a sealed room: exact 0, the estimate is leaked light
            rrmse = f"leak: mean {m.mean_estimate:.3g} W/m²"
        lines.append(f"| {r.family} | {r.label} | {_seconds(r.seconds)} | {stages} | {rrmse} | "
                     f"{100.0 * m.bias:+.1f}% | {_pct(m.p95_relative_error)} | {_pct(m.image_rrmse)} | {same_error} |")
    return "\n".join(lines) + "\n"


def rows_of(rows: list[Row], scene: str) -> list[Row]:
    return [r for r in rows if r.scene == scene]


def plot(rows: list[Row], path: Path) -> None:
    """Relative RMSE against seconds, one panel per scene, the Pareto front of the LPV rows drawn."""
    scenes = list(dict.fromkeys(r.scene for r in rows))
    figure, axes = plt.subplots(1, len(scenes), figsize=(5.2 * len(scenes), 4.4), squeeze=False)
    families = list(dict.fromkeys(r.family for r in rows))
    colours = {f: plt.cm.tab10(i % 10) for i, f in enumerate(families)}
    for axis, scene in zip(axes[0], scenes):
        scene_rows = [r for r in rows_of(rows, scene) if r.metrics is not None and r.seconds > 0]
        sealed = bool(scene_rows) and scene_rows[0].metrics.mean_reference == 0.0  # exact 0: plot the leaked light

        def error(r, sealed=sealed):
            return max(r.metrics.mean_estimate, 1e-9) if sealed else r.metrics.rrmse

        for family in families:
            chosen = [r for r in scene_rows if r.family == family]
            if chosen:
                marker = "s" if chosen[0].method != "lpv" else "o"
                axis.scatter([r.seconds for r in chosen], [error(r) for r in chosen], s=22, marker=marker,
                             color=colours[family], label=family)
        for transport, style in (("rays", "k-"), ("lpv", "k--")):
            baked = [r for r in scene_rows if r.method == "lpv" and r.settings.get("transport", "lpv") == transport]
            if baked:
                times = np.array([r.seconds for r in baked])
                errors = np.array([error(r) for r in baked])
                front = metrics.pareto_front(times, errors)
                order = np.argsort(times[front])
                axis.plot(times[front][order], errors[front][order], style, lw=1.0, label=f"{transport} transport: Pareto front")
        if scene_rows and not sealed:
            noise = scene_rows[0].metrics.reference_noise_rrmse
            axis.axhline(noise, color="grey", ls=":", lw=1.0, label="reference noise")
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel("seconds (LPV: bake; Cycles: render)")
        axis.set_ylabel("leaked light: mean indirect irradiance (W/m², exact 0)" if sealed else "relative RMSE of indirect irradiance")
        axis.set_title(scene)
        axis.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def image_strip(reference_image: np.ndarray, estimate_image: np.ndarray, surface: np.ndarray, title: str, path: Path) -> None:
    """reference | LPV | signed relative error, the first two on one exposure (the reference's
    99th percentile of luminance maps to white, then sRGB-like gamma) so they compare directly."""
    luminance = reference_image[surface] @ metrics.LUMINANCE_WEIGHTS
    white = float(np.percentile(luminance, 99.0)) if luminance.size else 1.0
    white = white if white > 0 else 1.0

    def exposed(image):
        return np.clip(image / white, 0.0, 1.0) ** (1.0 / 2.2)

    error = metrics.relative_error_image(estimate_image, reference_image, surface)
    figure, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    axes[0].imshow(exposed(reference_image))
    axes[0].set_title("Cycles reference (indirect irradiance)")
    axes[1].imshow(exposed(estimate_image))
    axes[1].set_title("LPV")
    heat = axes[2].imshow(error, cmap="RdBu_r", vmin=-1.0, vmax=1.0)
    axes[2].set_title("relative error (LPV − ref) / ref")
    figure.colorbar(heat, ax=axes[2], fraction=0.046)
    for axis in axes:
        axis.set_xticks([])
        axis.set_yticks([])
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def presets_table(rows: list[Row]) -> str:
    """The presets (sweep.PRESETS) per scene, next to the classic scheme at the same settings and
    to no indirect light at all."""
    import dataclasses

    from tools.accuracy.sweep import PRESETS

    scenes = list(dict.fromkeys(r.scene for r in rows))
    lines = ["### Presets", "",
             "| preset | settings | scene | bake s | rel. RMSE | bias | p95 rel. | image rel. RMSE (none: no indirect) "
             "| classic rel. RMSE at the same settings |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, point in PRESETS.items():
        for scene in scenes:
            found = [r for r in rows_of(rows, scene) if r.matches(point)]
            classic = [r for r in rows_of(rows, scene) if r.matches(dataclasses.replace(point, reemission="cosine"))]
            if not found:
                continue
            m = found[0].metrics
            classic_text = _pct(classic[0].metrics.rrmse) if classic else "—"
            lines.append(f"| {name} | {point.label} | {scene} | {_seconds(found[0].seconds)} | {_pct(m.rrmse)} | "
                         f"{100.0 * m.bias:+.1f}% | {_pct(m.p95_relative_error)} | {_pct(m.image_rrmse)} "
                         f"(none {_pct(m.image_rrmse_no_indirect)}) | {classic_text} |")
    return "\n".join(lines) + "\n"

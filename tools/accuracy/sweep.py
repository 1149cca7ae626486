"""The sweep: bake each sample scene at many settings, time every stage, and measure each bake's
error against the Cycles reference; the peers (Cycles at low sample counts, EEVEE's volume light
probe) are measured in the same run on the same pixels.

Two transports (Settings.transport). 'rays' (the default the add-on bakes with): probes traced
against the triangles and read with visibility; its points are a probe budget sweep at 256 rays,
a rays-per-probe sweep at one budget, and a resolution sweep. 'lpv' (the light propagation volume,
kept to compare against): a resolution x iterations grid with the directional re-emission plus
one-knob-at-a-time variations (shadow map size, occlusion, re-emission, backend): a full factorial
would be hundreds of bakes per scene, most of them answering no question. "beam re-emission" rows
show what keeping the light's direction inside each face's cone buys; the "classic" rows bake
with Kaplanyan's cosine re-emission, the textbook 6 x 5 scheme, with the flux-conservation fixes
of the engine issue (it has no first-step gain to turn back on).

Bake time is the engine's own per-stage timing (report.seconds: rays surfaces and gather; lpv RSM,
injection, geometry volume, propagation),
the median over `repeats` bakes; the lookup at the reference's pixels is not part of a bake
(the viewport and renders do it through the node group) and is not counted.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from addon.engine import SceneData, Settings, bake
from addon.engine.settings import DEFAULT_REEMISSION
from addon.engine.settings import PRESETS as ENGINE_PRESETS
from tools.accuracy import metrics

STAGES = ("surfaces", "gather", "bounces", "rsm", "inject", "occlusion", "propagate")


@dataclass(frozen=True)
class Point:
    """One bake configuration; `family` groups the rows of the table and plot."""

    family: str
    resolution: int
    iterations: int
    rsm_size: int = 1024
    occlusion: bool = True
    reemission: str = DEFAULT_REEMISSION
    backend: str = "gpu"
    transport: str = "lpv"
    rays: int = 256
    probe_budget: Optional[int] = None

    def settings(self, bounds) -> Settings:
        if self.transport == "rays":
            return Settings(resolution=self.resolution, bounds=bounds, backend=self.backend, transport="rays", rays=self.rays,
                            probe_budget=self.probe_budget)
        return Settings(resolution=self.resolution, bounds=bounds, iterations=self.iterations, rsm_size=self.rsm_size,
                        occlusion=self.occlusion, backend=self.backend, reemission=self.reemission, transport="lpv")

    @property
    def label(self) -> str:
        if self.transport == "rays":
            size = f"budget {self.probe_budget:,} probes" if self.probe_budget else f"{self.resolution}³"
            return f"rays: {size}, {self.rays} rays, " + ("numpy/Embree" if self.backend == "cpu" else "GPU")
        parts = [f"{self.resolution}³", f"{self.iterations} it", f"RSM {self.rsm_size}²"]
        if not self.occlusion:
            parts.append("no occlusion")
        if self.reemission != DEFAULT_REEMISSION:
            parts.append(f"{self.reemission} re-emission")
        parts.append("numpy" if self.backend == "cpu" else "GPU")
        return ", ".join(parts)


# What a user picks (docs/manual.md). Iterations scale with resolution: light moves one cell per step, so
# crossing the same room takes twice the steps at twice the resolution.
# The engine's presets (settings.PRESETS) as sweep points: each is a point of the grid below.
PRESETS = {name: Point("rays: presets" if values.get("transport") == "rays" else "resolution x iterations",
                       **{k: v for k, v in values.items() if k in {f.name for f in dataclasses.fields(Point)}},
                       backend="cpu" if values.get("transport") == "rays" else "gpu")
           for name, values in ENGINE_PRESETS.items()}


def rays_point(family: str, resolution: int = 32, rays: int = 256, probe_budget: Optional[int] = None, backend: str = "cpu") -> Point:
    return Point(family, resolution, 0, transport="rays", rays=rays, probe_budget=probe_budget, backend=backend)


def full_points(backend: str = "gpu") -> list[Point]:
    points = list(PRESETS.values())
    points += [rays_point("rays: probe budget", probe_budget=b) for b in (2500, 5000, 10000, 20000, 40000, 80000)]
    points += [rays_point("rays: rays per probe", probe_budget=20000, rays=r) for r in (64, 128, 512, 1024)]
    points += [rays_point("rays: resolution", resolution=r) for r in (16, 32, 64)]
    # The 'lpv' transport, kept to compare against: its grid, and one knob at a time around it.
    points += [Point("resolution x iterations", r, i, backend=backend) for r in (16, 32, 64) for i in (8, 16, 32, 64)]
    points += [Point("shadow map size", 32, 32, s, backend=backend) for s in (256, 2048)]
    points += [Point("no occlusion", r, i, occlusion=False, backend=backend) for r, i in ((16, 16), (32, 32))]
    points += [Point("beam re-emission", r, i, reemission="beam", backend=backend) for r, i in ((16, 32), (32, 32))]
    points += [Point("classic (cosine re-emission)", r, i, reemission="cosine", backend=backend) for r in (16, 32) for i in (16, 32)]
    if backend != "cpu":
        points += [Point("numpy backend", r, i, backend="cpu") for r, i in ((16, 16), (32, 32))]
    return _unique(points)


def quick_points(backend: str = "gpu") -> list[Point]:
    """The few points CI runs so the tool cannot rot."""
    return [rays_point("rays: probe budget", probe_budget=500, rays=32),
            Point("resolution x iterations", 8, 8, 128, backend=backend),
            Point("classic (cosine re-emission)", 8, 8, 128, reemission="cosine", backend=backend),
            Point("numpy backend", 8, 8, 128, backend="cpu")]


def _unique(points: list[Point]) -> list[Point]:
    """Drop a point that repeats another's settings (the first family named keeps it)."""
    seen, kept = set(), []
    for point in points:
        key = dataclasses.replace(point, family="")
        if key in seen:
            continue
        seen.add(key)
        kept.append(point)
    return kept


@dataclass
class ScenePixels:
    """The reference's surface pixels, flattened, and what the comparison needs of them."""

    position: np.ndarray
    normal: np.ndarray
    indirect: np.ndarray
    direct: np.ndarray
    albedo: np.ndarray
    noise: np.ndarray

    @classmethod
    def from_reference(cls, reference) -> "ScenePixels":
        s = reference.surface
        return cls(reference.position[s].astype(np.float32), reference.normal[s].astype(np.float32),
                   reference.indirect_irradiance[s], reference.direct_irradiance[s], reference.diffuse_color[s],
                   reference.indirect_noise_irradiance[s])

    def compare(self, estimate: np.ndarray) -> metrics.Metrics:
        return metrics.compare(estimate, self.indirect, self.direct, self.albedo, self.noise)


@dataclass
class Row:
    scene: str
    method: str  # "lpv", "cycles", "eevee"
    family: str
    label: str
    seconds: float
    stage_seconds: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    metrics: Optional[metrics.Metrics] = None
    note: str = ""

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["metrics"] = self.metrics.as_dict() if self.metrics is not None else None
        return data

    @classmethod
    def from_json(cls, data: dict) -> "Row":
        data = dict(data)
        data["metrics"] = metrics.Metrics(**data["metrics"]) if data.get("metrics") else None
        return cls(**data)

    def matches(self, point: "Point") -> bool:
        """This row is a bake of `point`'s settings (whatever family it was measured under)."""
        s = self.settings
        if s.get("transport", "lpv") != point.transport:
            return False
        if point.transport == "rays":
            return (self.method == "lpv" and s.get("rays") == point.rays and s.get("probe_budget") == point.probe_budget
                    and (point.probe_budget is not None or s.get("resolution") == point.resolution)
                    and (s.get("backend") == "cpu") == (point.backend == "cpu"))
        return (self.method == "lpv" and s.get("resolution") == point.resolution and s.get("iterations") == point.iterations
                and s.get("rsm_size") == point.rsm_size and s.get("occlusion") == point.occlusion
                and s.get("reemission") == point.reemission and (s.get("backend") == "cpu") == (point.backend == "cpu"))

    def flat(self) -> dict:
        out = {"scene": self.scene, "method": self.method, "family": self.family, "label": self.label,
               "seconds": self.seconds, "note": self.note}
        out.update({f"{k}_seconds": v for k, v in self.stage_seconds.items()})
        out.update(self.settings)
        if self.metrics is not None:
            out.update(self.metrics.as_dict())
        return out


def expected_seconds(point: Point) -> float:
    """A rough cost model (llvmpipe on this project's 2-core machine, docs/benchmarks.md): decides
    how many repeats a point can afford, nothing else."""
    if point.transport == "rays":  # ~1.5 M rays per second on numpy/Embree here, ~2 A / h^2 probes
        probes = point.probe_budget or 2.2 * 6.0 * point.resolution**2
        return 0.2 + probes * point.rays * 1.5 / 1.5e6
    per_step = 2.1 if point.backend != "cpu" else 8.8  # seconds per step at 128^3
    return 0.05 + per_step * (point.resolution / 128.0) ** 3 * point.iterations


def measure_point(scene_name: str, scene: SceneData, bounds, point: Point, pixels: ScenePixels, repeats: int) -> Row:
    """Bake `repeats` times; the row holds the median seconds per stage and the error of the bake."""
    runs = []
    for _ in range(max(1, repeats)):
        volume = bake(scene, point.settings(bounds))
        runs.append(volume.stats["seconds"])
    estimate = volume.irradiance(pixels.position, pixels.normal).astype(np.float64)
    stage_seconds = {stage: statistics.median(run.get(stage, 0.0) for run in runs) for stage in STAGES if any(stage in run for run in runs)}
    total = statistics.median(run["total"] for run in runs)
    stats = volume.stats
    settings = {"transport": point.transport, "resolution": point.resolution, "iterations": point.iterations, "rsm_size": point.rsm_size,
                "occlusion": point.occlusion, "reemission": point.reemission, "backend": stats["backend"],
                "cells": stats["cells"], "repeats": len(runs), "dims": stats["grid"].get("dims")}
    if point.transport == "rays":
        settings.update(rays=point.rays, probe_budget=point.probe_budget, probes=stats["probes"],
                        cell_size=stats["grid"].get("cell_size"))
    return Row(scene_name, "lpv", point.family, point.label, total, stage_seconds, settings, pixels.compare(estimate))


def cycles_peer_rows(scene_name: str, render: Callable[[int, int], tuple[np.ndarray, float]], pixels_mask,
                     pixels: ScenePixels, sample_counts) -> list[Row]:
    """Cycles itself at low sample counts: `render(samples, seed)` gives (pi x DiffInd image,
    seconds). A seed the reference did not use keeps the errors independent of its noise."""
    rows = []
    for samples in sample_counts:
        image, seconds = render(samples, 1000 + samples)
        estimate = image[pixels_mask].astype(np.float64)
        rows.append(Row(scene_name, "cycles", "Cycles path tracing", f"Cycles {samples} spp", seconds,
                        settings={"samples": samples}, metrics=pixels.compare(estimate)))
    return rows


def cycles_seconds_to_reach(rows: list[Row], target_rrmse: float) -> float:
    """Seconds Cycles needs for a relative RMSE of `target_rrmse`, interpolated log-log between
    measured sample counts; below the error of the most samples measured, extrapolated from there
    with error ~ 1/sqrt(samples) (Monte Carlo), time ~ samples. inf if there are no Cycles rows."""
    cycles_rows = sorted((r for r in rows if r.method == "cycles" and r.metrics is not None),
                         key=lambda r: r.settings["samples"])
    measured = [(max(r.seconds, 1e-6), r.metrics.rrmse) for r in cycles_rows]
    if not measured or not math.isfinite(target_rrmse) or target_rrmse <= 0.0:
        return math.inf
    if target_rrmse >= measured[0][1]:
        return measured[0][0]  # even the cheapest render is this good: its time is the floor
    for (t0, e0), (t1, e1) in zip(measured, measured[1:]):
        if e1 <= target_rrmse <= e0 and e0 > e1:
            w = math.log(e0 / target_rrmse) / math.log(e0 / e1)
            return math.exp(math.log(t0) + w * math.log(t1 / t0))
    # Below the most samples measured: error ~ samples^-1/2 ~ time^-1/2 from the last point.
    t, e = measured[-1]
    return t * (e / target_rrmse) ** 2

"""The baked light volume: what a bake returns, what the add-on writes back, what tests sample."""

from __future__ import annotations

import io
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import lookup
from .grid import Grid
from .report import BakeReport

FORMAT_VERSION = 1


def write_atomically(path, data: bytes) -> None:
    """Write `data` to a temporary name beside `path` and rename it over `path`: readers see the
    old file or the whole new one, never a part (also when the writer is killed)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@dataclass
class LightVolume:
    """grid: the cells; intensity_sh: float32 (3 colours, 4 SH coefficients, nz, ny, nx), the
    radiant intensity (W/sr) accumulated over the injected light and every propagation step;
    report: what the bake did (report.BakeReport: backend and why, seconds per stage, flux
    bookkeeping); a dict given here is read as BakeReport.from_json does. `stats` is the report
    as a plain dict.
    cascades: the coarser levels of a cascaded bake (planner.cascade_grids), each a LightVolume
    whose box holds the one before it, twice its cell size; this volume is the finest level. A
    point reads the finest level it lies well inside of (lookup.cascade_weight blends each level
    with the next coarser one over the second cell inside the level's faces that the coarser
    level reaches beyond)."""

    grid: Grid
    intensity_sh: np.ndarray
    report: BakeReport = field(default_factory=BakeReport)
    cascades: list = field(default_factory=list)

    def __post_init__(self) -> None:
        if not isinstance(self.report, BakeReport):
            self.report = BakeReport.from_json(self.report)
        expected = (3, 4) + self.grid.shape_zyx
        if self.intensity_sh.shape != expected:
            raise ValueError(f"intensity_sh must have shape {expected}, got {self.intensity_sh.shape}")

    @property
    def stats(self) -> dict:
        """The report as the plain dict it is stored as (BakeReport.to_json()): a copy."""
        return self.report.to_json()

    @property
    def levels(self) -> list["LightVolume"]:
        """Finest first: this volume, then its cascades."""
        return [self] + list(self.cascades)

    def irradiance(self, points, normals, backend: str = "cpu") -> np.ndarray:
        """Indirect irradiance (W/m^2, float32 (N, 3)) at points (N, 3) with unit normals (N, 3);
        with cascades, the levels blended by lookup.cascade_weight (finest first)."""
        if backend == "cpu":
            level_irradiance = [lookup.irradiance_cpu(v.intensity_sh, v.grid, points, normals) for v in self.levels]
        else:
            from .backends import select_backend

            chosen, _ = select_backend(backend)
            level_irradiance = [chosen.irradiance(v.intensity_sh, v.grid, points, normals) for v in self.levels]
        if len(level_irradiance) == 1:
            return level_irradiance[0]
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = level_irradiance[-1].astype(np.float64)
        levels = self.levels
        for k in range(len(levels) - 2, -1, -1):  # coarse to fine
            w = lookup.cascade_weight(levels[k].grid, levels[k + 1].grid, p)[:, None]
            out = w * level_irradiance[k] + (1.0 - w) * out
        return out.astype(np.float32)

    def to_arrays(self) -> dict:
        """The volume as named arrays (save, the stage cache): every level's SH and grid."""
        arrays = {"format_version": np.array(FORMAT_VERSION), "report": np.array(json.dumps(self.report.to_json())),
                  "levels": np.array(len(self.levels))}
        for k, level in enumerate(self.levels):
            suffix = "" if k == 0 else f"_{k}"
            arrays["intensity_sh" + suffix] = level.intensity_sh
            arrays["grid" + suffix] = np.array(json.dumps(level.grid.to_json()))
        return arrays

    @staticmethod
    def from_arrays(data, where: str = "the arrays") -> "LightVolume":
        version = int(data["format_version"])
        if version != FORMAT_VERSION:
            raise ValueError(f"{where}: light volume format {version}, this version reads {FORMAT_VERSION}")
        count = int(data["levels"]) if "levels" in data else 1
        levels = []
        for k in range(count):
            suffix = "" if k == 0 else f"_{k}"
            grid = Grid.from_json(json.loads(str(data["grid" + suffix])))
            levels.append(LightVolume(grid, np.array(data["intensity_sh" + suffix], copy=True)))
        finest = levels[0]
        # "stats": the same record, as volumes saved before the typed report wrote it.
        finest.report = BakeReport.from_json(json.loads(str(data["report"] if "report" in data else data["stats"])))
        finest.cascades = levels[1:]
        return finest

    def save(self, path) -> None:
        """Write an .npz file (lossless). The file appears whole or not at all: it is written to a
        temporary name beside the target and renamed."""
        buffer = io.BytesIO()
        np.savez(buffer, **self.to_arrays())
        write_atomically(Path(path), buffer.getvalue())

    @staticmethod
    def load(path) -> "LightVolume":
        with np.load(path, allow_pickle=False) as data:
            return LightVolume.from_arrays({name: data[name] for name in data.files}, str(path))

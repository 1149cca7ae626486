"""The baked light volume: what a bake returns, what the add-on writes back, what tests sample."""

from __future__ import annotations

import io
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from . import lookup
from .grid import Grid
from .report import BakeReport

FORMAT_VERSION = 2  # 2: incident radiance SH band 0-2, probe mask, planes, lookup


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


LOOKUPS = ("visible", "offset")  # lookup.py: probes read with visibility; the classic half-cell offset
LEVEL_ARRAYS = ("probe_mask", "planes", "plane_visibility", "anchors", "intensity_sh")  # a level's optional arrays


@dataclass
class LightVolume:
    """The light of a bake on its grid.

    radiance_sh: float32 (3 colours, 9 SH coefficients, nz, ny, nx), the incident radiance at the
    cell centres in W / (m^2 sr), real SH band 0-2 in sh.SH9_ORDER over the direction the light
    arrives from. lookup: how a shading point reads it (lookup.irradiance): 'visible' (transport
    'rays': the probes of its dual cell that it can see, with probe_mask and planes) or 'offset'
    (transport 'lpv': trilinear half a cell along the normal).
    probe_mask: bool (nz, ny, nx), the probes that were traced (None: every cell holds light).
    planes: float32 (K, 4, dz, dy, dx), the dual cells' surface planes (visibility.py; None: none).
    plane_visibility: float32 (K, 8, dz, dy, dx), each surface piece's fraction of free segments
    to each corner probe of its dual cell, and anchors: float32 (K, 4, dz, dy, dx), the mean of
    each piece's samples from its dual cell's centre and the piece's half thickness with the
    sides of its plane it closes packed in (visibility.pack_anchor_w; None: the plane tests
    alone). Anchors of 3 components (a bake saved before the half thickness existed) read as half
    thickness 0, and a fourth component without the flags as no side closed: the lookup they were
    baked for.
    intensity_sh: the 'lpv' transport's own result, float32 (3, 4, nz, ny, nx): the radiant
    intensity (W/sr) accumulated over the injected light and every propagation step, which
    radiance_sh is derived from (from_intensity); None for other transports.
    report: what the bake did (report.BakeReport: backend and why, seconds per stage, flux
    bookkeeping); a dict given here is read as BakeReport.from_json does. `stats` is the report
    as a plain dict.
    cascades: the coarser levels of a cascaded bake (cascade_layout.cascade_grids), each a LightVolume
    whose box holds the one before it, twice its cell size; this volume is the finest level. A
    point reads the finest level it lies well inside of (lookup.cascade_weight blends each level
    with the next coarser one over the second cell inside the level's faces that the coarser
    level reaches beyond)."""

    grid: Grid
    radiance_sh: np.ndarray
    report: BakeReport = field(default_factory=BakeReport)
    cascades: list = field(default_factory=list)
    probe_mask: Optional[np.ndarray] = None
    planes: Optional[np.ndarray] = None
    lookup: str = "visible"
    plane_visibility: Optional[np.ndarray] = None
    anchors: Optional[np.ndarray] = None
    intensity_sh: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if not isinstance(self.report, BakeReport):
            self.report = BakeReport.from_json(self.report)
        expected = (3, 9) + self.grid.shape_zyx
        if self.radiance_sh.shape != expected:
            raise ValueError(f"radiance_sh must have shape {expected}, got {self.radiance_sh.shape}")
        if self.lookup not in LOOKUPS:
            raise ValueError(f"lookup must be one of {LOOKUPS}, got {self.lookup!r}")
        if self.probe_mask is not None and self.probe_mask.shape != self.grid.shape_zyx:
            raise ValueError(f"probe_mask must have shape {self.grid.shape_zyx}, got {self.probe_mask.shape}")
        if self.planes is not None:
            dual = tuple(int(n) for n in np.maximum(np.asarray(self.grid.shape_zyx) - 1, 1))
            if self.planes.ndim != 5 or self.planes.shape[1] != 4 or self.planes.shape[2:] != dual:
                raise ValueError(f"planes must have shape (K, 4) + {dual}, got {self.planes.shape}")
        if self.anchors is not None and self.anchors.ndim == 5 and self.anchors.shape[1] == 3:
            self.anchors = np.concatenate([self.anchors, np.zeros_like(self.anchors[:, :1])], axis=1)
        for name, width in (("plane_visibility", 8), ("anchors", 4)):
            array = getattr(self, name)
            if array is not None and (self.planes is None or array.shape != (self.planes.shape[0], width) + self.planes.shape[2:]):
                raise ValueError(f"{name} must have shape (K, {width}, dz, dy, dx) of the planes'")
        if self.intensity_sh is not None and self.intensity_sh.shape != (3, 4) + self.grid.shape_zyx:
            raise ValueError(f"intensity_sh must have shape {(3, 4) + self.grid.shape_zyx}, got {self.intensity_sh.shape}")

    @classmethod
    def from_intensity(cls, grid: Grid, intensity_sh: np.ndarray, report=None) -> "LightVolume":
        """The volume of the 'lpv' transport: radiance from the accumulated intensity
        (lookup.intensity_to_radiance), read with the half-cell offset."""
        intensity_sh = np.asarray(intensity_sh, dtype=np.float32)
        return cls(grid, lookup.intensity_to_radiance(intensity_sh, grid), report if report is not None else BakeReport(),
                   lookup="offset", intensity_sh=intensity_sh)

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
            level_irradiance = [lookup.volume_irradiance_cpu(v, points, normals) for v in self.levels]
        else:
            from .backends import select_backend

            chosen, _ = select_backend(backend)
            level_irradiance = [chosen.volume_irradiance(v, points, normals) for v in self.levels]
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
        """The volume as named arrays (save, the stage cache): every level's light and grid."""
        arrays = {"format_version": np.array(FORMAT_VERSION), "report": np.array(json.dumps(self.report.to_json())),
                  "levels": np.array(len(self.levels))}
        for k, level in enumerate(self.levels):
            suffix = "" if k == 0 else f"_{k}"
            arrays["radiance_sh" + suffix] = level.radiance_sh
            arrays["grid" + suffix] = np.array(json.dumps(level.grid.to_json()))
            arrays["lookup" + suffix] = np.array(level.lookup)
            for name in LEVEL_ARRAYS:
                if getattr(level, name) is not None:
                    arrays[name + suffix] = getattr(level, name)
        return arrays

    @staticmethod
    def from_arrays(data, where: str = "the arrays") -> "LightVolume":
        """The inverse of to_arrays; also reads format 1 (before the rays transport: intensity SH
        only, read as from_intensity)."""
        version = int(data["format_version"])
        if version not in (1, FORMAT_VERSION):
            raise ValueError(f"{where}: light volume format {version}, this version reads 1 and {FORMAT_VERSION}")
        count = int(data["levels"]) if "levels" in data else 1
        levels = []
        for k in range(count):
            suffix = "" if k == 0 else f"_{k}"
            grid = Grid.from_json(json.loads(str(data["grid" + suffix])))
            if version == 1:
                levels.append(LightVolume.from_intensity(grid, np.array(data["intensity_sh" + suffix], copy=True)))
                continue
            optional = {name: np.array(data[name + suffix], copy=True) for name in LEVEL_ARRAYS if name + suffix in data}
            levels.append(LightVolume(grid, np.array(data["radiance_sh" + suffix], copy=True), lookup=str(data["lookup" + suffix]),
                                      **optional))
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

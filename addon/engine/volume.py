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
    stats: what the bake did (backend and why, seconds per stage, flux bookkeeping)."""

    grid: Grid
    intensity_sh: np.ndarray
    stats: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        expected = (3, 4) + self.grid.shape_zyx
        if self.intensity_sh.shape != expected:
            raise ValueError(f"intensity_sh must have shape {expected}, got {self.intensity_sh.shape}")

    def irradiance(self, points, normals, backend: str = "cpu") -> np.ndarray:
        """Indirect irradiance (W/m^2, float32 (N, 3)) at points (N, 3) with unit normals (N, 3)."""
        if backend == "cpu":
            return lookup.irradiance_cpu(self.intensity_sh, self.grid, points, normals)
        from .backends import select_backend

        chosen, _ = select_backend(backend)
        return chosen.irradiance(self.intensity_sh, self.grid, points, normals)

    def save(self, path) -> None:
        """Write an .npz file (lossless). The file appears whole or not at all: it is written to a
        temporary name beside the target and renamed."""
        path = Path(path)
        buffer = io.BytesIO()
        np.savez(
            buffer,
            format_version=np.array(FORMAT_VERSION),
            intensity_sh=self.intensity_sh,
            grid=np.array(json.dumps(self.grid.to_json())),
            stats=np.array(json.dumps(self.stats)),
        )
        write_atomically(path, buffer.getvalue())

    @staticmethod
    def load(path) -> "LightVolume":
        with np.load(path, allow_pickle=False) as data:
            version = int(data["format_version"])
            if version != FORMAT_VERSION:
                raise ValueError(f"{path}: light volume format {version}, this version reads {FORMAT_VERSION}")
            grid = Grid.from_json(json.loads(str(data["grid"])))
            return LightVolume(grid, data["intensity_sh"].copy(), json.loads(str(data["stats"])))

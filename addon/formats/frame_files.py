"""The files of one baked frame, their names, and the JSON sidecar that lists its levels.

Files (one set per frame, in the output folder):
    lpv_r_0001.exr, lpv_g_0001.exr, lpv_b_0001.exr   one RGBA float atlas per colour (level 0)
    lpv_r_l1_0001.exr, lpv_g_l1_0001.exr, ...         the same for cascade level k >= 1 (tag lk)
    lpv_levels_0001.json                              the frame's levels: grid, atlas, files
    lpv_volume_g1_0001.vdb                            OpenVDB float grids for the Volume object
The level tag comes before the frame number, which stays the last digits of the name (Blender's
image sequences replace those). The JSON sidecar (levels_record) is what a frame is read back
from (frame_levels): the number of levels, each level's grid and atlas layout, its files.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

from ..engine import lookup
from ..engine.grid import Grid
from .atlas import COLOURS, AtlasLayout, volume_from_atlas
from .exr import read_exr


def level_file_names(frame: int, level: int) -> dict[str, str]:
    """The atlas names of one level of a frame, by colour: level 0 "lpv_r_0001.exr", level k >= 1
    "lpv_r_lk_0001.exr"."""
    tag = "" if level == 0 else f"l{level}_"
    return {c: f"lpv_{c}_{tag}{frame:04d}.exr" for c in COLOURS}


def levels_file_name(frame: int) -> str:
    """The frame's sidecar: its levels' grids, atlas layouts and files (levels_record)."""
    return f"lpv_levels_{frame:04d}.json"


def frame_file_names(frame: int, generation: int, levels: int = 1) -> dict[str, str]:
    """Every file of a frame: level 0's atlases under "r", "g", "b", level k's under "r_lk",
    "g_lk", "b_lk", the sidecar under "levels", the OpenVDB file under "volume"."""
    names = dict(level_file_names(frame, 0))
    for level in range(1, levels):
        names.update({f"{c}_l{level}": name for c, name in level_file_names(frame, level).items()})
    names["levels"] = levels_file_name(frame)
    names["volume"] = vdb_file_name(frame, generation)
    return names


def vdb_file_name(frame: int, generation: int) -> str:
    """Blender caches every .vdb it reads by path for the whole session and never re-reads it, so
    a re-bake must not reuse a path: the name carries a generation (one per write_back) before
    the frame number (the last digits, which Blender's sequence replaces)."""
    return f"lpv_volume_g{generation}_{frame:04d}.vdb"


def extra_level_files(directory: str, frame: int, levels: int) -> list[str]:
    """This frame's atlases of levels >= `levels` in the folder (a deeper bake of the frame)."""
    pattern = re.compile("lpv_[" + "".join(COLOURS) + r"]_l(\d+)_" + re.escape(f"{frame:04d}") + r"\.exr")
    found = []
    for name in sorted(os.listdir(directory)):
        match = pattern.fullmatch(name)
        if match and int(match.group(1)) >= levels:
            found.append(os.path.join(directory, name))
    return found


# --- the levels sidecar -------------------------------------------------------------------------

LEVELS_FORMAT = 1


def levels_record(frame: int, levels: list) -> dict:
    """The sidecar of a frame written with `levels` (LightVolume levels, finest first)."""
    entries = []
    for k, level in enumerate(levels):
        layout = AtlasLayout.for_grid(level.grid)
        entries.append({"level": k, "grid": level.grid.to_json(),
                        "atlas": {**asdict(layout), "width": layout.width, "height": layout.height},
                        "radiance_scale": lookup.irradiance_scale(level.grid), "files": level_file_names(frame, k)})
    return {"format": LEVELS_FORMAT, "frame": int(frame), "levels": entries}


def write_levels_file(path: str, record: dict) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(record, f, indent=1)


@dataclass(frozen=True)
class FrameLevel:
    """One level of a frame on disk, as its sidecar describes it: paths by colour."""

    grid: Grid
    layout: AtlasLayout
    paths: dict


def frame_levels(directory: str, frame: int) -> Optional[list[FrameLevel]]:
    """The levels of the frame's files (finest first) from its sidecar; None when the sidecar is
    missing, unreadable or not this format (a frame written before sidecars: its levels are
    unknown, so it counts as not on disk)."""
    try:
        with open(os.path.join(directory, levels_file_name(frame)), encoding="utf-8") as f:
            record = json.load(f)
        if record.get("format") != LEVELS_FORMAT or int(record.get("frame")) != int(frame) or not record["levels"]:
            return None
        levels = []
        for k, entry in enumerate(record["levels"]):
            grid = Grid.from_json(entry["grid"])
            layout = AtlasLayout.for_grid(grid)
            if int(entry["level"]) != k or {key: int(entry["atlas"][key]) for key in asdict(layout)} != asdict(layout):
                return None
            paths = {c: os.path.join(directory, os.path.basename(entry["files"][c])) for c in COLOURS}
            levels.append(FrameLevel(grid, layout, paths))
        return levels
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def read_level_radiance(level: FrameLevel) -> np.ndarray:
    """A level's radiance SH (3, 4, nz, ny, nx) from its three atlases; ValueError when a file
    does not have the level's atlas size."""
    atlases = [read_exr(level.paths[c]) for c in COLOURS]
    expected = (level.layout.height, level.layout.width, 4)
    for colour, atlas in zip(COLOURS, atlases):
        if atlas.shape != expected:
            raise ValueError(f"{level.paths[colour]} is {atlas.shape[1]} x {atlas.shape[0]}, the level's atlas is "
                             f"{expected[1]} x {expected[0]}")
    return volume_from_atlas(atlases, level.layout)

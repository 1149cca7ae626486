"""The files of one baked frame, their names, and the JSON sidecar that lists its levels.

Files (one set per frame, in the output folder):
    lpv_probes_0001.exr        level 0's probes image: radiance SH and probe mask (atlas.py)
    lpv_planes_0001.exr        level 0's planes image, for a 'visible' level only
    lpv_probes_l1_0001.exr,    the same for cascade level k >= 1 (tag lk)
    lpv_planes_l1_0001.exr
    lpv_levels_0001.json       the frame's levels: grid, lookup, layouts, files
    lpv_volume_g1_0001.vdb     OpenVDB float grids for the Volume object (vdb.py)
The level tag comes before the frame number, which stays the last digits of the name (Blender's
image sequences replace those). The JSON sidecar (levels_record) is what a frame is read back
from (frame_levels, read_level): the number of levels, each level's grid, lookup, whether it has
a probe mask, the SH bands that hold light, its image layouts and files; read_level rebuilds the
level's LightVolume (radiance_sh, probe_mask, planes with their pieces, lookup) bit for bit.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..engine.grid import Grid
from ..engine.volume import LOOKUPS, LightVolume
from .atlas import PagedLayout, planes_from_image, sh_bands, volume_from_probes
from .exr import read_exr

IMAGE_KINDS = ("probes", "planes")  # a level's images, in this order


def level_file_names(frame: int, level: int) -> dict[str, str]:
    """The image names of one level of a frame, by kind: level 0 "lpv_probes_0001.exr" and
    "lpv_planes_0001.exr", level k >= 1 "lpv_probes_lk_0001.exr", ... A level without planes
    ('offset' lookup) writes the probes image only."""
    tag = "" if level == 0 else f"l{level}_"
    return {kind: f"lpv_{kind}_{tag}{frame:04d}.exr" for kind in IMAGE_KINDS}


def level_images(volume) -> tuple[str, ...]:
    """The image kinds a level writes: both for a 'visible' level with planes, else "probes"."""
    return IMAGE_KINDS if volume.lookup == "visible" and volume.planes is not None else ("probes",)


def levels_file_name(frame: int) -> str:
    """The frame's sidecar: its levels' grids, lookups, layouts and files (levels_record)."""
    return f"lpv_levels_{frame:04d}.json"


def frame_file_names(frame: int, generation: int, levels: int = 1) -> dict[str, str]:
    """Every possible file of a frame: level 0's images under "probes", "planes", level k's
    under "probes_lk", "planes_lk", the sidecar under "levels", the OpenVDB file under "volume"."""
    names = dict(level_file_names(frame, 0))
    for level in range(1, levels):
        names.update({f"{kind}_l{level}": name for kind, name in level_file_names(frame, level).items()})
    names["levels"] = levels_file_name(frame)
    names["volume"] = vdb_file_name(frame, generation)
    return names


def vdb_file_name(frame: int, generation: int) -> str:
    """Blender caches every .vdb it reads by path for the whole session and never re-reads it, so
    a re-bake must not reuse a path: the name carries a generation (one per write_back) before
    the frame number (the last digits, which Blender's sequence replaces)."""
    return f"lpv_volume_g{generation}_{frame:04d}.vdb"


# Every image file name a frame may have had: this format's, and the per-colour atlases of the
# format before it (lpv_r_0001.exr, lpv_g_l1_0001.exr, ...); and its OpenVDB files of any generation.
_IMAGE_FILE = re.compile(r"lpv_(?:probes|planes|[rgb])_(?:l\d+_)?(\d+)\.exr")
_VDB_FILE = re.compile(r"lpv_volume_g\d+_(\d+)\.vdb")


def _frame_files(directory: str, frame: int, pattern) -> list[str]:
    return [os.path.join(directory, name) for name in sorted(os.listdir(directory))
            if (match := pattern.fullmatch(name)) and int(match.group(1)) == int(frame)]


def stale_level_files(directory: str, frame: int, keep) -> list[str]:
    """This frame's image files in the folder that are not among `keep` (names): the images of
    levels a deeper bake of the frame had, the planes of a level that now has none, the atlases of
    the earlier format."""
    keep = set(keep)
    return [path for path in _frame_files(directory, frame, _IMAGE_FILE) if os.path.basename(path) not in keep]


def frame_vdb_files(directory: str, frame: int) -> list[str]:
    """The frame's OpenVDB files of every generation (another process's bake of the frame, a farm
    worker's, has its own generation)."""
    return _frame_files(directory, frame, _VDB_FILE)


def link_or_copy(source: str, destination: str) -> None:
    """`destination` becomes the same file as `source`: a hard link (no bytes written; a file
    that is replaced later gets a new inode, so the link keeps the old content), or a copy where
    the file system has no hard links."""
    try:
        os.link(source, destination)
    except OSError:
        import shutil

        shutil.copyfile(source, destination)


# --- the levels sidecar -------------------------------------------------------------------------

LEVELS_FORMAT = 3  # 2: probes (SH9 and mask) and planes images per level; 3: the planes image's pieces pages


def level_layouts(volume) -> tuple[PagedLayout, Optional[PagedLayout]]:
    """The probes layout and (for a level that writes one) the planes layout of a level."""
    planes = PagedLayout.planes(volume.grid, volume.planes.shape[0], volume.plane_visibility is not None) \
        if "planes" in level_images(volume) else None
    return PagedLayout.probes(volume.grid), planes


def levels_record(frame: int, levels: list, key: Optional[str] = None, same_as: Optional[int] = None) -> dict:
    """The sidecar of a frame written with `levels` (LightVolume levels, finest first). key: the
    content key of the frame's inputs (blender.frames.frame_key), so that another process can tell
    the files are current without the .blend that baked them (a farm's re-run); same_as: the frame
    whose files this frame's are (hard links, link_or_copy)."""
    entries = []
    for k, level in enumerate(levels):
        probes, planes = level_layouts(level)
        names = level_file_names(frame, k)
        entries.append({"level": k, "grid": level.grid.to_json(), "lookup": level.lookup,
                        "probe_mask": level.probe_mask is not None, "bands": sh_bands(level.radiance_sh),
                        "probes": probes.to_json(), "planes": planes.to_json() if planes is not None else None,
                        "plane_count": int(level.planes.shape[0]) if planes is not None else 0,
                        "files": {kind: names[kind] for kind in level_images(level)}})
    record = {"format": LEVELS_FORMAT, "frame": int(frame), "levels": entries}
    if key is not None:
        record["key"] = key
    if same_as is not None:
        record["same_as"] = int(same_as)
    return record


def stored_frame_key(directory: str, frame: int) -> Optional[str]:
    """The content key the frame's sidecar was written with, or None (no sidecar, or none kept)."""
    try:
        with open(os.path.join(directory, levels_file_name(frame)), encoding="utf-8") as f:
            record = json.load(f)
        return record.get("key") if record.get("format") == LEVELS_FORMAT else None
    except (OSError, ValueError, AttributeError):
        return None


def write_levels_file(path: str, record: dict) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(record, f, indent=1)


@dataclass(frozen=True)
class FrameLevel:
    """One level of a frame on disk, as its sidecar describes it: paths by image kind."""

    grid: Grid
    lookup: str
    probe_mask: bool
    bands: int
    probes: PagedLayout
    planes: Optional[PagedLayout]
    paths: dict
    plane_count: int = 0  # K (the planes image has K pages, or 4 K with pieces)


def frame_levels(directory: str, frame: int) -> Optional[list[FrameLevel]]:
    """The levels of the frame's files (finest first) from its sidecar; None when the sidecar is
    missing, unreadable, not this format or inconsistent (a frame written before this format: it
    counts as not on disk)."""
    try:
        with open(os.path.join(directory, levels_file_name(frame)), encoding="utf-8") as f:
            record = json.load(f)
        if record.get("format") != LEVELS_FORMAT or int(record.get("frame")) != int(frame) or not record["levels"]:
            return None
        levels = []
        for k, entry in enumerate(record["levels"]):
            grid = Grid.from_json(entry["grid"])
            lookup = entry["lookup"]
            probes = PagedLayout.probes(grid)
            count = int(entry["plane_count"])
            planes = None
            if entry["planes"] is not None:
                planes = PagedLayout.planes(grid, count, pieces=int(entry["planes"]["pages"]) != count)
            kinds = ("probes", "planes") if planes is not None else ("probes",)
            if (int(entry["level"]) != k or lookup not in LOOKUPS or (planes is not None and lookup != "visible")
                    or entry["probes"] != probes.to_json() or (planes is not None and entry["planes"] != planes.to_json())
                    or sorted(entry["files"]) != sorted(kinds) or int(entry["bands"]) not in (1, 2, 3)):
                return None
            paths = {kind: os.path.join(directory, os.path.basename(entry["files"][kind])) for kind in kinds}
            levels.append(FrameLevel(grid, lookup, bool(entry["probe_mask"]), int(entry["bands"]), probes, planes, paths, count))
        return levels
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def _read(path: str, layout: PagedLayout) -> np.ndarray:
    image = read_exr(path)
    if image.shape != (layout.height, layout.width, 4):
        raise ValueError(f"{path} is {image.shape[1]} x {image.shape[0]}, the level's image is {layout.width} x {layout.height}")
    return image


def read_level(level: FrameLevel) -> LightVolume:
    """A level's LightVolume from its images (radiance_sh, probe_mask, planes and lookup as they
    were written; no report, no intensity SH); ValueError when a file does not have the level's
    image size."""
    radiance, mask = volume_from_probes(_read(level.paths["probes"], level.probes), level.probes)
    planes = visibility = anchors = None
    if level.planes is not None:
        planes, visibility, anchors = planes_from_image(_read(level.paths["planes"], level.planes), level.planes, level.plane_count)
    return LightVolume(level.grid, radiance, probe_mask=mask if level.probe_mask else None, planes=planes, lookup=level.lookup,
                       plane_visibility=visibility, anchors=anchors)

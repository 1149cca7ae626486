"""Write a baked LightVolume back into Blender: the frame's files, the images and the Volume
datablock that read them, the "LPV Indirect" node group, the material insertions that add the
indirect light, and the "LPV Volume" object. This module orchestrates (write_back, clear); the
jobs are done by
    addon.formats   the files, bpy-free: the probes and planes images (atlas), EXR files (exr), the OpenVDB
                    writer (vdb), file names and the levels sidecar (frame_files), the file
                    transaction (staging)
    nodegroup       the node group: built from the levels' grids, lookups, bands, planes and images,
                    its signature, the frames and levels it records
    materials       inserting the group into materials and removing it
    marks           the marker that tells the datablocks and nodes made here from the artist's

Datablocks. Level 0's images are "LPV Probes" and (for a 'visible' level with planes) "LPV Planes"
(IMAGE_NAMES), level k >= 1's "LPV Probes Lk", "LPV Planes Lk" (image_name); each carries its
level (LEVEL_PROPERTY) and kind (KIND_PROPERTY). Images: Non-Color, alpha CHANNEL_PACKED (page 0's
alpha is the probe mask, never premultiplied), float, sequences over the baked frames. The OpenVDB
file and the Volume object show level 0's band 0-1 only: they are a display aid, the lighting is
in the images.

Transactions. write_back writes every file under a temporary name first, then moves the frame's
old files aside and renames the new ones into place, then builds new datablocks under temporary
names and only at the very end swaps them in for the old ones (ID.user_remap). If anything fails,
every datablock change is undone, the old files are put back, and the exception propagates.

write_back looks its helpers up in this module's globals when it runs (write_exr, write_vdb,
write_levels_file, load_image, build_node_group, load_volume_data, insert_into_material, ...),
so a test or a benchmark can replace or wrap one of them here.
"""

from __future__ import annotations

import os
import time
from typing import Callable, Optional

import bpy
import numpy as np

from ..formats.atlas import planes_image, probes_image, sh_bands
from ..formats.exr import write_exr
from ..formats.frame_files import (
    frame_file_names,
    frame_vdb_files,
    level_file_names,
    level_images,
    level_layouts,
    levels_record,
    link_or_copy,
    stale_level_files,
    vdb_file_name,
    write_levels_file,
)
from ..formats.staging import StagedFiles
from ..formats.vdb import GRID_NAMES as VDB_GRID_NAMES
from ..formats.vdb import write_vdb
from .marks import MARKER, PENDING_SUFFIX, is_ours
from .materials import insert_into_material, materials_of, remove_from_material
from .nodegroup import (
    GroupLevel,
    SequenceFrames,
    build_node_group,
    group_frames,
    group_signature,
    parts_of,
    remove_tree,
    same_sequence,
    sequence_bands,
)

NODE_GROUP_NAME = "LPV Indirect"
VOLUME_OBJECT_NAME = "LPV Volume"
IMAGE_NAMES = {"probes": "LPV Probes", "planes": "LPV Planes"}  # level 0's images, by kind
LEVEL_PROPERTY = "lpv_level"  # on every image: the cascade level it holds
KIND_PROPERTY = "lpv_image"  # on every image: "probes" or "planes"


# --- the output folder -------------------------------------------------------------------------


def output_directory(scene) -> str:
    """scene.lpv.output_dir as an absolute path. '//' is the .blend file's folder; an unsaved file
    has none, so (as Blender's own caches do) it falls back to the session's temporary folder."""
    settings = getattr(scene, "lpv", None)
    configured = settings.output_dir if settings is not None else "//lpv/"
    if configured.startswith("//") and not bpy.data.filepath:
        return os.path.join(bpy.app.tempdir, configured[2:])
    return bpy.path.abspath(configured)


class OutputError(RuntimeError):
    """The output folder cannot take the bake's files. Its message is the one line the artist
    sees: it names the folder and says why (the log keeps the underlying error)."""


def _output_error(directory: str, exc: OSError) -> OutputError:
    if isinstance(exc, (FileExistsError, NotADirectoryError)) and exc.filename and os.path.exists(exc.filename):
        reason = f"{exc.filename} is a file, not a folder"
    elif exc.strerror:
        reason = exc.strerror
    else:
        reason = " ".join(str(exc).split())
    return OutputError(f"cannot write the bake's files to the output folder {directory}: {reason}")


def import_openvdb():
    """Blender's bundled OpenVDB module, which only bpy makes importable (the tests read the
    written files back with it; addon.formats.vdb writes them without it)."""
    bpy.utils.expose_bundled_modules()
    import openvdb

    return openvdb


# --- undo --------------------------------------------------------------------------------------


class _UndoLog:
    """Datablock changes register how to undo themselves before they are made; rollback runs
    them newest first."""

    def __init__(self) -> None:
        self._steps: list[Callable[[], None]] = []

    def push(self, undo: Callable[[], None]) -> None:
        self._steps.append(undo)

    def rollback(self) -> None:
        while self._steps:
            step = self._steps.pop()
            try:
                step()
            except Exception:  # keep undoing the rest; the original error is what gets raised
                pass


# --- datablocks --------------------------------------------------------------------------------


def image_name(kind: str, level: int) -> str:
    """Level 0: "LPV Probes", "LPV Planes" (IMAGE_NAMES); level k >= 1: "LPV Probes Lk", ..."""
    return IMAGE_NAMES[kind] if level == 0 else f"{IMAGE_NAMES[kind]} L{level}"


def load_image(name: str, path: str, level: int = 0, kind: str = "probes"):
    """A new image datablock `name` reading the image sequence at `path` (level `level`'s
    probes or planes image)."""
    image = bpy.data.images.load(path, check_existing=False)
    image.name = name
    image[MARKER] = True
    image[LEVEL_PROPERTY] = level
    image[KIND_PROPERTY] = kind
    image.source = "SEQUENCE"
    image.colorspace_settings.name = "Non-Color"
    image.alpha_mode = "CHANNEL_PACKED"
    image.use_half_precision = False  # SH differences and plane offsets need float precision, not half's 11 bits
    image.filepath = bpy.path.relpath(path) if bpy.data.filepath else path
    return image


def load_volume_data(name: str, path: str, frames: SequenceFrames):
    """A new Volume datablock `name` reading the OpenVDB sequence at `path` over `frames`;
    RuntimeError (and no datablock) when Blender cannot load this frame's file."""
    data = bpy.data.volumes.new(name)
    data[MARKER] = True
    data.filepath = bpy.path.relpath(path) if bpy.data.filepath else path
    # Load (and so check) this frame's file before making it a sequence: an original datablock's
    # sequence frame is only set during depsgraph evaluation, so load() would look for frame 0.
    if not data.grids.load():
        message = data.grids.error_message
        bpy.data.volumes.remove(data)
        raise RuntimeError(f"Blender could not load {path}: {message}")
    data.is_sequence = True
    data.frame_start = frames.start
    data.frame_duration = frames.duration
    data.frame_offset = frames.offset
    data.sequence_mode = "EXTEND"
    return data


def _replace(old, new, final_name: str, collection) -> None:
    """Point every user of `old` at `new`, remove `old`, and give `new` the final name."""
    if old is not None:
        old.user_remap(new)
        collection.remove(old)
    new.name = final_name


def existing(collection, name: str):
    """The datablock `name` in `collection` if the write-back made it (is_ours), else None."""
    item = collection.get(name)
    return item if item is not None and is_ours(item) else None


def write_back(scene, volume, frame: int, object_names: list[str], write_volume: bool = True,
               frame_key: Optional[str] = None, same_as: Optional[int] = None) -> dict:
    """Write the frame's files and (re)create the datablocks that show the volume (every cascade
    level of it); see the module docstring. Returns a report: files, image names, node group,
    volume object, materials, levels. write_volume=False leaves the OpenVDB file and the Volume
    object as they are (the live preview's intermediate steps: the VDB is the display aid that
    costs most to write, and the lighting is in the images). frame_key goes into the frame's
    sidecar; same_as: a frame of the same sequence whose files hold this very volume (a reused
    frame): its files are hard-linked instead of written again (frame_files.link_or_copy)."""
    started = time.perf_counter()
    levels = list(getattr(volume, "levels", [volume]))
    grid = volume.grid
    for level in levels:
        arrays = [level.radiance_sh] + [a for a in (level.planes, level.plane_visibility, level.anchors) if a is not None]
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("the light volume holds NaN or infinite values")
    layouts = [level_layouts(level) for level in levels]  # (probes, planes or None) per level
    kinds = [level_images(level) for level in levels]
    settings = getattr(scene, "lpv", None)
    intensity = float(settings.intensity) if settings is not None else 1.0

    old_group = existing(bpy.data.node_groups, NODE_GROUP_NAME)
    # A sequence shares its levels (grid, lookup, planes of each): the node group reads every
    # frame's images the same way. Other levels restart the sequence; within one, each level
    # reads the SH bands the frame that needs most of them has.
    frame_levels = [GroupLevel(level.grid, level.lookup, sh_bands(level.radiance_sh),
                               level.planes.shape[0] if planes is not None else 0, {}, level.plane_visibility is not None)
                    for level, (_, planes) in zip(levels, layouts)]
    same_levels = same_sequence(old_group, frame_levels)
    bands = sequence_bands(old_group, [g.bands for g in frame_levels]) if same_levels else [g.bands for g in frame_levels]
    frames_baked = sorted(set((group_frames(old_group) if same_levels else []) + [int(frame)]))
    frames = SequenceFrames.for_frames(frames_baked)

    directory = output_directory(scene)
    old_volume_data = existing(bpy.data.volumes, VOLUME_OBJECT_NAME)
    old_generation = int(old_volume_data.get("lpv_generation", 0)) if old_volume_data is not None else 0
    generation = old_generation + 1 if write_volume else old_generation
    names = frame_file_names(frame, generation, len(levels))
    paths = {key: os.path.join(directory, name) for key, name in names.items()}
    level_paths = [{kind: os.path.join(directory, name) for kind, name in level_file_names(frame, k).items() if kind in kinds[k]}
                   for k in range(len(levels))]

    files = StagedFiles()
    undo = _UndoLog()
    try:
        grid_names: list[str] = []
        try:
            files.make_directory(directory)
            source = _same_files(directory, same_as, frame, len(levels), kinds, old_generation)
            for k, (level, (probes, planes)) in enumerate(zip(levels, layouts)):
                if source is not None:
                    for kind in kinds[k]:
                        files.stage(level_paths[k][kind], lambda tmp, path=source[(k, kind)]: link_or_copy(path, tmp))
                    continue
                image = probes_image(level.radiance_sh, level.probe_mask, probes)
                files.stage(level_paths[k]["probes"], lambda tmp, image=image: write_exr(tmp, image))
                if planes is not None:
                    image = planes_image(level.planes, planes, level.plane_visibility, level.anchors)
                    files.stage(level_paths[k]["planes"], lambda tmp, image=image: write_exr(tmp, image))
            record = levels_record(frame, levels, frame_key, same_as if source is not None else None)
            files.stage(paths["levels"], lambda tmp: write_levels_file(tmp, record))
            if write_volume and source is not None and "volume" in source:
                files.stage(paths["volume"], lambda tmp: link_or_copy(source["volume"], tmp))
                grid_names.extend(VDB_GRID_NAMES)
            elif write_volume:  # level 0 only, band 0-1: a display aid
                files.stage(paths["volume"], lambda tmp: grid_names.extend(write_vdb(tmp, levels[0].radiance_sh, grid)))
            files.place()
            # The other frames of the sequence move to this generation's names; this frame's old
            # file goes once the new one is in use.
            for other in frames_baked if write_volume else []:
                old_path = os.path.join(directory, vdb_file_name(other, old_generation))
                if other != frame and os.path.exists(old_path):
                    files.move(old_path, os.path.join(directory, vdb_file_name(other, generation)))
            # Images of this frame the new files do not include (deeper levels, planes of a level
            # that has none now, an earlier format's atlases) go with the new files.
            written = {os.path.basename(path) for level_path in level_paths for path in level_path.values()}
            for path in stale_level_files(directory, frame, written):
                files.delete_on_commit(path)
            # The frame's OpenVDB files of other generations (another process baked the frame).
            keep_vdb = vdb_file_name(frame, generation if write_volume else old_generation)
            for path in frame_vdb_files(directory, frame):
                if os.path.basename(path) != keep_vdb:
                    files.delete_on_commit(path)
        except OSError as exc:  # missing, read-only or full: say which folder, in one line
            raise _output_error(directory, exc) from exc
        if write_volume:
            files.delete_on_commit(os.path.join(directory, vdb_file_name(frame, old_generation)))

        images: list[dict] = []
        for k in range(len(levels)):
            images.append({})
            for kind in kinds[k]:
                image = images[k][kind] = load_image(image_name(kind, k) + PENDING_SUFFIX, level_paths[k][kind], k, kind)
                undo.push(lambda image=image: bpy.data.images.remove(image))
        group_levels = [GroupLevel(g.grid, g.lookup, b, g.planes, by_kind, g.pieces) for g, b, by_kind in zip(frame_levels, bands, images)]
        # The node group is a function of the levels (grids, lookups, bands, planes), the
        # sequence's frames and the intensity, not of the light: when those are unchanged (a
        # re-bake of the same frame, every step of the live preview) the old group is kept and
        # only its images are swapped.
        signature = group_signature(group_levels, frames_baked, intensity)
        reuse_group = old_group is not None and old_group.get("lpv_signature") == signature
        if reuse_group:
            group = old_group
        else:
            group = build_node_group(NODE_GROUP_NAME + PENDING_SUFFIX, group_levels, frames, intensity)
            undo.push(lambda: remove_tree(group))
            group["lpv_frames"] = frames_baked
            group["lpv_signature"] = signature

        volume_data = volume_object = None
        if write_volume:
            volume_data = load_volume_data(VOLUME_OBJECT_NAME + PENDING_SUFFIX, paths["volume"], frames)
            undo.push(lambda: bpy.data.volumes.remove(volume_data))
            volume_data["lpv_generation"] = generation
            volume_object = existing(bpy.data.objects, VOLUME_OBJECT_NAME)
        if write_volume and volume_object is None:
            volume_object = bpy.data.objects.new(VOLUME_OBJECT_NAME, volume_data)
            volume_object[MARKER] = True
            undo.push(lambda: bpy.data.objects.remove(volume_object))
            # A display aid: it would fog F12 renders, and the indirect light is in the materials.
            volume_object.hide_render = True
            volume_object.display_type = "WIRE"
            scene.collection.objects.link(volume_object)

        touched, skipped = [], {}
        for material in materials_of(object_names):
            # A re-bake rebuilds the insertion from scratch, so it can never be inserted twice; the
            # insertion is a function of the untouched material, so undo rebuilds it as it was.
            had_insertion = remove_from_material(material)

            def undo_material(material=material, had_insertion=had_insertion):
                remove_from_material(material)
                if had_insertion and old_group is not None:
                    insert_into_material(material, old_group)

            undo.push(undo_material)
            reason = insert_into_material(material, group)
            if reason is None:
                touched.append(material.name)
            else:
                skipped[material.name] = reason

        # The swap: nothing above touched the old datablocks' users, and nothing here can fail
        # short of Blender itself failing.
        if write_volume:
            displaced_data = volume_object.data if volume_object.data is not volume_data else None
            _replace(displaced_data, volume_data, VOLUME_OBJECT_NAME, bpy.data.volumes)
        if not reuse_group:
            old_parts = parts_of(old_group)  # the old group's nested groups go with it
            _replace(old_group, group, NODE_GROUP_NAME, bpy.data.node_groups)
            for part in old_parts:
                bpy.data.node_groups.remove(part)
        final_names = set()
        for k, by_kind in enumerate(images):  # a kept group's image nodes follow the remap
            for kind, image in by_kind.items():
                final = image_name(kind, k)
                final_names.add(final)
                _replace(existing(bpy.data.images, final), image, final, bpy.data.images)
        # Images this volume does not have (a deeper cascade set, or planes, baked before; an
        # earlier format's): the old group that read them is gone (other levels never keep it).
        for image in [i for i in bpy.data.images if is_ours(i) and i.name not in final_names]:
            bpy.data.images.remove(image)
    except BaseException:
        undo.rollback()
        files.rollback()
        raise
    files.commit()

    return {
        "frame": int(frame),
        "frames_in_sequence": frames_baked,
        "output_dir": directory,
        "files": {"exr": list(level_paths[0].values()), "vdb": paths["volume"] if write_volume else None,
                  "exr_levels": [list(p.values()) for p in level_paths], "images": level_paths,
                  "levels": paths["levels"]},
        "volume_written": write_volume,
        "levels": len(levels),
        "lookups": [level.lookup for level in levels],
        "bands": bands,
        "images": [image_name(kind, k) for k in range(len(levels)) for kind in kinds[k]],
        "node_group": NODE_GROUP_NAME,
        "node_group_reused": reuse_group,
        "volume_object": VOLUME_OBJECT_NAME,
        "vdb_grids": grid_names,
        "atlas": layouts[0][0].to_json(),
        "level_layouts": [{"probes": probes.to_json(), "planes": planes.to_json() if planes is not None else None}
                          for probes, planes in layouts],
        "materials": touched,
        "materials_skipped": skipped,
        "seconds": time.perf_counter() - started,
    }


def _same_files(directory: str, same_as: Optional[int], frame: int, level_count: int, kinds, generation: int) -> Optional[dict]:
    """The files of frame `same_as` to link for `frame`, by (level, kind) and "volume" (its
    OpenVDB file, when on disk), or None (no source frame, or one of its images is missing: the
    frame is written in full)."""
    if same_as is None or int(same_as) == int(frame):
        return None
    source = {}
    for k in range(level_count):
        for kind, name in level_file_names(same_as, k).items():
            if kind in kinds[k]:
                source[(k, kind)] = os.path.join(directory, name)
    if not all(os.path.isfile(path) for path in source.values()):
        return None
    vdb = os.path.join(directory, vdb_file_name(same_as, generation))
    if os.path.isfile(vdb):
        source["volume"] = vdb
    return source


def clear(scene) -> dict:
    """Undo every write_back: remove the inserted nodes (restoring the Surface links), the node
    group, the images (every cascade level's), the Volume object and its data. Files on disk are
    kept."""
    started = time.perf_counter()
    materials = [m.name for m in bpy.data.materials if remove_from_material(m)]
    removed = {"materials": materials}
    collections = (("objects", bpy.data.objects), ("node_groups", bpy.data.node_groups), ("images", bpy.data.images), ("volumes", bpy.data.volumes))
    for key, collection in collections:
        ours = [item for item in collection if is_ours(item)]
        removed[key] = [item.name for item in ours]
        for item in ours:
            collection.remove(item)
    removed["files_kept"] = output_directory(scene)
    removed["note"] = "files on disk are not deleted"
    removed["seconds"] = time.perf_counter() - started
    return removed

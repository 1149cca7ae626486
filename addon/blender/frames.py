"""Baking several frames (a moving sun, moving objects) into one LPV image/VDB sequence, reusing
frames whose engine inputs did not change, and baking on render.

    frame_list(scene)                  the frames scene.lpv.frame_mode asks for
    frame_key(extraction, settings)    content hash of everything the engine reads for one frame
    bake_frames(scene, frames, ...)    bake (or reuse) every frame; one report for all
    BakeRun                            the same, one step at a time (the modal operator drives it)
    is_up_to_date / ensure_frame       for bake on render
    register() / unregister()          the render_pre handler of bake on render

Reuse. A frame's key is a sha256 over the triangles, albedos, every sun, the resolved Settings
(bounds included) and a fingerprint of the engine's code. Equal keys give the same volume, so a
frame whose key equals one baked earlier in the same call takes that LightVolume (no engine run)
and only its files are written. Keys survive the call in scene["lpv_frame_keys"] (JSON,
{frame: key}): a frame whose stored key still matches, that is still in the node group's
sequence and whose files are on disk is kept as it is (nothing written); a frame whose key
matches another frame's stored key is read back from that frame's EXR files and written again.

One grid per sequence. writeback keeps the frames of one sequence only while their grid is the
same. With explicit bounds (Object, Manual) every frame has the same grid anyway. With Scene bounds
the engine would fit each frame's own box, so moving geometry would give every frame another grid
and each frame would restart the sequence. Here the union of the frames' boxes is taken first and
every frame is baked with the explicit bounds of the grid the engine would fit to that union
(`auto_grid_bounds`: the box of engine.grid.grid_for(union, None, resolution), which make_grid
reproduces exactly: same cell size, dims and origin). When a sequence already exists and its
stored bounds (scene["lpv_sequence_bounds"]) still hold the new frames with the auto rule's
margin, those bounds are kept so the earlier frames stay in the sequence.

Bake on render. A render_pre handler: Blender calls render_pre for a still (F12, -f) and for every
frame of an animation (Ctrl F12, -a), after it has set scene.frame_current to the frame and before
it builds the render's depsgraph, so what the handler writes is what the frame renders (checked
with the bpy module: bpy.ops.render.render(write_still=True) and animation=True). frame_change_pre
is not used: the render calls it after render_pre while it evaluates that frame, too late to add
datablocks safely and needless since render_pre already runs per frame. From the UI Blender runs
render_pre on the render job's thread: there the handler bakes only with Render > Lock Interface
on (the usual rule for handlers that change data during renders) and otherwise logs a warning."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Callable, Optional

import bpy
import numpy as np
from bpy.app.handlers import persistent

from ..engine import BakeCancelled, LightVolume, Settings, lookup
from ..engine.grid import grid_for, make_grid
from ..engine.volume import FORMAT_VERSION
from . import extract, pipeline, writeback

log = logging.getLogger(__name__)

# Bump when anything that changes a bake's result changes outside the engine's own files
# (extraction rules, how settings are resolved here).
KEY_VERSION = 1
KEYS_PROPERTY = "lpv_frame_keys"
BOUNDS_PROPERTY = "lpv_sequence_bounds"

ProgressFn = Callable[[str, float], None]

_active: set[int] = set()  # BakeRuns started and not yet finished or aborted


def baking() -> bool:
    """Whether a frame bake is under way (it moves the scene from frame to frame: depsgraph
    handlers such as the viewport auto-update should leave those updates alone)."""
    return bool(_active)


# --- which frames ------------------------------------------------------------------------------


def frame_list(scene) -> list[int]:
    """The frames scene.lpv.frame_mode asks for, in order."""
    lpv = scene.lpv
    if lpv.frame_mode == "CURRENT":
        return [int(scene.frame_current)]
    if lpv.frame_mode == "SCENE":
        start, end = int(scene.frame_start), int(scene.frame_end)
        label = "The scene's frame range"
    elif lpv.frame_mode == "CUSTOM":
        start, end = int(lpv.frame_start), int(lpv.frame_end)
        label = "The custom frame range"
    else:
        raise ValueError(f"Unknown frame mode {lpv.frame_mode!r}")
    if end < start:
        raise ValueError(f"{label} ends before it starts (End {end} < Start {start})")
    return list(range(start, end + 1))


# --- keys ----------------------------------------------------------------------------------------


_engine_fingerprint: Optional[str] = None


def engine_fingerprint() -> str:
    """sha256 of the engine's Python files and the GPU shaders: a code change invalidates keys."""
    global _engine_fingerprint
    if _engine_fingerprint is None:
        digest = hashlib.sha256()
        package = Path(__file__).resolve().parents[1]  # addon/
        sources = sorted((package / "engine").glob("*.py"))
        for shaders in (package / "shaders", package.parent / "shaders"):
            if shaders.is_dir():
                sources += sorted(p for p in shaders.iterdir() if p.is_file())
        for path in sources:
            if path.name == "bench.py":
                continue
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
        _engine_fingerprint = digest.hexdigest()
    return _engine_fingerprint


def frame_key(extraction: extract.Extraction, settings: Settings) -> str:
    """Content hash of one frame's engine inputs: triangles, albedo, suns, every Settings field
    (bounds included), the volume format version and the engine's code."""
    digest = hashlib.sha256()
    digest.update(f"lpv-frame-key {KEY_VERSION} format {FORMAT_VERSION} engine {engine_fingerprint()}\n".encode())
    scene = extraction.scene
    for name, array in (("triangles", scene.triangles), ("albedo", scene.albedo)):
        array = np.ascontiguousarray(array, dtype=np.float32)
        digest.update(f"{name} {array.shape}\n".encode())
        digest.update(array.tobytes())
    for sun in scene.suns:
        digest.update(np.asarray(sun.direction + sun.irradiance, dtype=np.float64).tobytes())
    fields = dataclasses.asdict(settings)
    fields.pop("memory_budget_bytes", None)  # decides whether a bake may run, not what it computes
    digest.update(json.dumps(fields, sort_keys=True, default=list).encode())
    return digest.hexdigest()


# --- one grid for the sequence -------------------------------------------------------------------


def auto_grid_bounds(lower, upper, resolution) -> tuple:
    """Explicit bounds that give exactly the grid the engine's auto bounds (the box plus one
    cell, engine.grid.grid_for) fit to the box [lower, upper]: that grid's own box."""
    grid = grid_for((np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)), None, resolution)
    return tuple(float(v) for v in grid.origin), tuple(float(v) for v in grid.upper)


def _holds(bounds, resolution, lower, upper) -> bool:
    """Whether a sequence grid (explicit bounds) keeps the box [lower, upper] inside with the auto
    rule's margin (half a cell on every side)."""
    grid = make_grid(bounds[0], bounds[1], resolution)
    margin = 0.5 * grid.cell_size * (1.0 - 1e-6)
    return bool(np.all(np.asarray(lower) >= np.asarray(grid.origin) + margin)
                and np.all(np.asarray(upper) <= np.asarray(grid.upper) - margin))


def _stored_json(scene, name: str, default):
    try:
        return json.loads(scene.get(name, "")) if scene.get(name) else default
    except (TypeError, ValueError):
        return default


def _stored_json_text(text: str) -> dict:
    try:
        value = json.loads(text) if text else {}
    except ValueError:
        return {}
    return value if isinstance(value, dict) and "error" not in value else {}


def stored_keys(scene) -> dict[int, str]:
    return {int(frame): key for frame, key in _stored_json(scene, KEYS_PROPERTY, {}).items()}


def _store_keys(scene, keys: dict[int, str]) -> None:
    scene[KEYS_PROPERTY] = json.dumps({str(f): k for f, k in sorted(keys.items())})


def forget(scene) -> None:
    """Drop the stored keys and sequence bounds (Clear LPV)."""
    for name in (KEYS_PROPERTY, BOUNDS_PROPERTY):
        if name in scene:
            del scene[name]


def _sequence_frames() -> list[int]:
    return writeback._group_frames(writeback._existing(bpy.data.node_groups, writeback.NODE_GROUP_NAME))


# --- scene access --------------------------------------------------------------------------------


def _depsgraph(scene):
    """The evaluated depsgraph of the scene at its current frame (the operator's kind)."""
    context = bpy.context
    if context.scene == scene and context.view_layer is not None:
        return context.evaluated_depsgraph_get()
    depsgraph = scene.view_layers[0].depsgraph
    depsgraph.update()
    return depsgraph


def _go_to(scene, frame: int, force: bool = False):
    """Move the scene to `frame` and evaluate it. At the current frame nothing is re-evaluated
    (unless `force`): a bake of the frame on screen bakes what is on screen, un-keyed edits included."""
    if force or scene.frame_current != frame or scene.frame_subframe != 0.0:
        scene.frame_set(frame)
    return _depsgraph(scene)


# --- the run -------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Pending:
    frame: int
    job: pipeline.BakeJob
    key: str
    future: concurrent.futures.Future
    started: float


class BakeRun:
    """Bakes `frames` one after another. step(wait) advances: it reads the next frame and starts
    the engine, or collects a finished engine run and writes the frame back. With wait=False it
    never blocks (the modal operator's timer calls it); bake_frames calls it with wait=True.

    The file changes frame by frame: each frame's write-back is transactional, so a frame is in the
    sequence whole or not at all. Cancelling (should_cancel, polled between frames and passed to
    the engine) keeps the frames already written; the frame in progress is not written."""

    def __init__(self, scene, frames, overrides: Optional[dict] = None, progress: Optional[ProgressFn] = None,
                 should_cancel: Optional[Callable[[], bool]] = None, grid_frames=None,
                 on_frame: Optional[Callable[[dict], None]] = None) -> None:
        self.scene = scene
        self.frames = [int(f) for f in frames]
        if not self.frames:
            raise ValueError("no frames to bake")
        self.overrides = dict(overrides or {})
        self.progress = progress
        self.should_cancel = should_cancel
        self.on_frame = on_frame
        self.grid_frames = sorted(set(int(f) for f in grid_frames) | set(self.frames)) if grid_frames else list(self.frames)
        self.original_frame = (int(scene.frame_current), float(scene.frame_subframe))
        self.entries: list[dict] = []
        self.volumes: dict[str, tuple[int, LightVolume]] = {}  # key -> (frame, volume) of this call
        self.keys = stored_keys(scene)
        self.bounds: Optional[tuple] = None  # the sequence's explicit bounds when bounds come from the scene
        self.last_report: Optional[dict] = None
        # What the last-bake box shows while no frame of this run has been written (every frame
        # up to date): the report of the bake that is in the file.
        self.previous_report: dict = _stored_json_text(scene.lpv.last_report)
        self.started = time.perf_counter()
        self.index = 0
        self.pending: Optional[_Pending] = None
        self.done = False
        self.warnings: list[str] = []
        self._prepared = False
        self.force_frame_set = False  # bake on render: evaluate the frame as the render will

    # The sequence's grid (Scene bounds): union of the grid frames' boxes, or the stored bounds.
    def _resolve_bounds(self) -> None:
        self._prepared = True
        if "bounds" in self.overrides or self.scene.lpv.bounds_mode != "SCENE":
            return
        resolution = None
        lower = upper = None
        for frame in self.grid_frames:
            self._check_cancel()
            job = pipeline.prepare(self.scene, _go_to(self.scene, frame, self.force_frame_set), self.overrides or None)
            lo, hi = job.extraction.scene.bounds()
            lower = lo if lower is None else np.minimum(lower, lo)
            upper = hi if upper is None else np.maximum(upper, hi)
            resolution = job.settings.resolution
        stored = _stored_json(self.scene, BOUNDS_PROPERTY, None)
        others = set(_sequence_frames()) - set(self.frames)
        if (stored and others and stored.get("resolution") == _jsonable_resolution(resolution)
                and _holds(stored["bounds"], resolution, lower, upper)):
            self.bounds = (tuple(stored["bounds"][0]), tuple(stored["bounds"][1]))
        else:
            self.bounds = auto_grid_bounds(lower, upper, resolution)

    def _check_cancel(self) -> None:
        if self.should_cancel is not None and self.should_cancel():
            raise BakeCancelled(f"the bake was cancelled after {len(self.entries)} of {len(self.frames)} frames")

    def _report_progress(self, label: str, fraction: float) -> None:
        if self.progress is not None:
            self.progress(label, min(1.0, (self.index + fraction) / len(self.frames)))

    def step(self, wait: bool = True) -> bool:
        """Advance; returns True when every frame is done. Raises BakeCancelled or the failure
        (the frame current before the run is restored first)."""
        _active.add(id(self))
        try:
            if not self._prepared:
                self._resolve_bounds()
            if self.pending is not None:
                if not wait and not self.pending.future.done():
                    return False
                self._collect()
            elif self.index < len(self.frames):
                self._check_cancel()
                self._start(self.frames[self.index])
            if self.index >= len(self.frames) and self.pending is None:
                self._finish_run()
            return self.done
        except BaseException:
            self.abort()
            raise

    def run(self) -> dict:
        while not self.step(wait=True):
            pass
        return self.report

    def abort(self) -> None:
        _active.discard(id(self))
        if self.pending is not None and not self.pending.future.done():
            self.pending.future.cancel()
        self.pending = None
        self._restore_frame()
        if self.entries:
            self._store_report()

    def _restore_frame(self) -> None:
        frame, subframe = self.original_frame
        if self.scene.frame_current != frame or self.scene.frame_subframe != subframe:
            self.scene.frame_set(frame, subframe=subframe)

    def _start(self, frame: int) -> None:
        self._report_progress(f"frame {frame}", 0.0)
        job = pipeline.prepare(self.scene, _go_to(self.scene, frame, self.force_frame_set), self.overrides or None)
        if job.settings.bounds is None:
            job.settings = dataclasses.replace(job.settings, bounds=self.bounds)
        key = frame_key(job.extraction, job.settings)
        started = time.perf_counter()
        if self._is_current(frame, key):
            self._done(frame, {"frame": frame, "action": "kept", "key": key, "seconds": 0.0})
            return
        if key in self.volumes:
            source, volume = self.volumes[key]
            self._write(job, key, volume, {"action": "reused", "from_frame": source}, started)
            return
        source = next((f for f, k in self.keys.items() if k == key and f != frame and self._files_exist(f)), None)
        if source is not None:
            volume = self._read_back(source, job.settings)
            if volume is not None:
                self.volumes[key] = (source, volume)
                self._write(job, key, volume, {"action": "reused", "from_frame": source}, started)
                return

        def engine_progress(stage, fraction, frame=frame):
            self._report_progress(f"frame {frame}", fraction)

        future = pipeline.run_engine(job, engine_progress, self.should_cancel)
        self.pending = _Pending(frame, job, key, future, started)

    def _collect(self) -> None:
        pending, self.pending = self.pending, None
        volume = pending.future.result()
        self.volumes[pending.key] = (pending.frame, volume)
        self._write(pending.job, pending.key, volume, {"action": "baked"}, pending.started)

    def _write(self, job, key: str, volume: LightVolume, entry: dict, started: float) -> None:
        # write_back's sequence logic is by frame number; the job's frame is the scene's frame.
        report = pipeline.finish(self.scene, job, volume)
        self.last_report = report
        sequence = set(report.get("write_back", {}).get("frames_in_sequence", [job.frame]))
        if self.keys and not set(self.keys) <= sequence:
            dropped = sorted(set(self.keys) - sequence)
            self.warnings.append(f"the grid changed: frames {_ranges(dropped)} are no longer in the sequence")
        self.keys = {f: k for f, k in self.keys.items() if f in sequence}
        self.keys[job.frame] = key
        _store_keys(self.scene, self.keys)
        if self.bounds is not None:
            self.scene[BOUNDS_PROPERTY] = json.dumps({"bounds": [list(self.bounds[0]), list(self.bounds[1])],
                                                       "resolution": _jsonable_resolution(job.settings.resolution)})
        self._done(job.frame, {"frame": job.frame, **entry, "key": key, "seconds": time.perf_counter() - started,
                               "engine_seconds": volume.stats.get("seconds", {}).get("total", 0.0) if entry["action"] == "baked" else 0.0})

    def _done(self, frame: int, entry: dict) -> None:
        self.entries.append(entry)
        self.index += 1
        self._report_progress(f"frame {frame}", 0.0)
        if self.on_frame is not None:
            self.on_frame(entry)

    def _is_current(self, frame: int, key: str) -> bool:
        return self.keys.get(frame) == key and frame in _sequence_frames() and self._files_exist(frame)

    def _files_exist(self, frame: int) -> bool:
        directory = writeback.output_directory(self.scene)
        data = writeback._existing(bpy.data.volumes, writeback.VOLUME_OBJECT_NAME)
        generation = int(data.get("lpv_generation", 0)) if data is not None else 0
        names = writeback.frame_file_names(frame, generation)
        return all(os.path.isfile(os.path.join(directory, name)) for name in names.values())

    def _read_back(self, frame: int, settings: Settings) -> Optional[LightVolume]:
        """The volume of an earlier bake of `frame` from its EXR files (radiance SH back to
        intensity SH), for a frame whose key is the same."""
        try:
            grid = make_grid(settings.bounds[0], settings.bounds[1], settings.resolution)
            layout = writeback.AtlasLayout.for_grid(grid)
            directory = writeback.output_directory(self.scene)
            names = writeback.frame_file_names(frame, 0)
            atlases = [writeback.read_exr(os.path.join(directory, names[c])) for c in writeback.COLOURS]
            if any(a.shape != (layout.height, layout.width, 4) for a in atlases):
                return None
            radiance = writeback.volume_from_atlas(atlases, layout)
            intensity = (radiance.astype(np.float64) / lookup.irradiance_scale(grid)).astype(np.float32)
        except Exception as exc:  # unreadable files: bake instead
            log.warning("LPV: could not read back frame %d (%s); baking it", frame, exc)
            return None
        stats = {"backend": "files", "device": f"read back from frame {frame}", "grid": grid.to_json(),
                 "cells": grid.cell_count, "iterations": settings.iterations, "rsm_size": settings.rsm_size,
                 "seconds": {"total": 0.0}}
        return LightVolume(grid, intensity, stats)

    def _finish_run(self) -> None:
        _active.discard(id(self))
        self._restore_frame()
        self._store_report()
        self.done = True

    @property
    def report(self) -> dict:
        counts = {action: sum(1 for e in self.entries if e["action"] == action) for action in ("baked", "reused", "kept")}
        total = len(self.frames)
        parts = [f"{counts['baked']} baked", f"{counts['reused']} reused"]
        if counts["kept"]:
            parts.append(f"{counts['kept']} already up to date")
        summary = f"{total} frame{'s' if total != 1 else ''}: " + ", ".join(parts)
        if len(self.entries) < total:
            summary += f" ({total - len(self.entries)} not done)"
        base = dict(self.last_report or self.previous_report or {})
        base.update({
            "frames": self.entries,
            "frames_requested": self.frames,
            "totals": {**counts, "frames": total, "seconds": time.perf_counter() - self.started},
            "summary": summary,
            "sequence_bounds": [list(self.bounds[0]), list(self.bounds[1])] if self.bounds else None,
        })
        base["warnings"] = list(base.get("warnings", [])) + self.warnings
        return base

    def _store_report(self) -> None:
        self.scene.lpv.last_report = json.dumps(pipeline._jsonable(self.report))


def _jsonable_resolution(resolution):
    return list(resolution) if isinstance(resolution, (tuple, list)) else int(resolution)


def _ranges(frames: list[int]) -> str:
    out, start = [], None
    for i, f in enumerate(frames):
        if start is None:
            start = f
        if i + 1 == len(frames) or frames[i + 1] != f + 1:
            out.append(str(start) if start == f else f"{start}-{f}")
            start = None
    return ", ".join(out)


def bake_frames(scene, frames, overrides: Optional[dict] = None, progress: Optional[ProgressFn] = None,
                should_cancel: Optional[Callable[[], bool]] = None, grid_frames=None, on_frame=None) -> dict:
    """Bake every frame in `frames` into the sequence, synchronously; see the module docstring.
    progress(f"frame {frame}", fraction of all frames) is called (from the engine's thread while
    the engine runs). `grid_frames`: more frames whose boxes the sequence's grid must hold (Scene
    bounds), so that separately baked sub-ranges share a grid. Returns the report, also kept in
    scene.lpv.last_report. Raises BakeCancelled (frames already written stay) or the failure."""
    return BakeRun(scene, frames, overrides, progress, should_cancel, grid_frames, on_frame).run()


# --- bake on render ------------------------------------------------------------------------------


def is_up_to_date(scene, frame: int, force_frame_set: bool = False) -> bool:
    """Whether `frame` is in the baked sequence with its files on disk and the key of the scene as
    it is now at that frame. Moves the scene to `frame` to read it, then back."""
    run = BakeRun(scene, [frame])
    run.force_frame_set = force_frame_set
    try:
        run._resolve_bounds()
        job = pipeline.prepare(scene, _go_to(scene, frame, force_frame_set))
        if job.settings.bounds is None:
            job.settings = dataclasses.replace(job.settings, bounds=run.bounds)
        return run._is_current(frame, frame_key(job.extraction, job.settings))
    finally:
        run._restore_frame()


def ensure_frame(scene, frame: int, force_frame_set: bool = False) -> bool:
    """Bake `frame` if its bake is missing or stale (reusing a frame with the same key where there
    is one); returns whether it baked or wrote anything (False: it was up to date)."""
    run = BakeRun(scene, [frame])
    run.force_frame_set = force_frame_set
    return run.run()["frames"][0]["action"] != "kept"


_in_handler = False


def _safe_to_change_data(scene) -> bool:
    """Writing datablocks from the render job's thread while the interface is live can crash
    Blender; headless renders, main-thread renders and a locked interface are safe."""
    return bpy.app.background or threading.current_thread() is threading.main_thread() or scene.render.use_lock_interface


@persistent
def _render_pre(scene, *args) -> None:
    global _in_handler
    settings = getattr(scene, "lpv", None)
    if _in_handler or settings is None or not settings.bake_on_render:
        return
    if not _safe_to_change_data(scene):
        log.warning("LPV bake on render skipped for frame %d: enable Render > Lock Interface "
                    "(the render runs this handler on its own thread)", scene.frame_current)
        return
    _in_handler = True
    try:
        started = time.perf_counter()
        # The render evaluates the frame from its animation: so does the bake (force_frame_set).
        baked = ensure_frame(scene, scene.frame_current, force_frame_set=True)
        log.info("LPV bake on render, frame %d: %s (%.2f s)", scene.frame_current,
                 "baked" if baked else "up to date", time.perf_counter() - started)
    except Exception as exc:  # a render must not die of the bake; it renders with what is there
        log.error("LPV bake on render failed for frame %d: %s", scene.frame_current, exc, exc_info=exc)
        print(f"LPV bake on render failed for frame {scene.frame_current}: {' '.join(str(exc).split())}")
    finally:
        _in_handler = False


def register() -> None:
    if _render_pre not in bpy.app.handlers.render_pre:
        bpy.app.handlers.render_pre.append(_render_pre)


def unregister() -> None:
    # Handlers are compared by identity; a reloaded module leaves an old function behind, so
    # remove by name too.
    for handler in list(bpy.app.handlers.render_pre):
        if handler is _render_pre or getattr(handler, "__module__", None) == __name__ and handler.__name__ == "_render_pre":
            bpy.app.handlers.render_pre.remove(handler)

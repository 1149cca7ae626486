"""Baking several frames (a moving sun, moving objects) into one LPV image/VDB sequence, reusing
frames whose engine inputs did not change, and baking on render.

    frame_list(scene)                  the frames scene.lpv.frame_mode asks for
    frame_key(job)                     content hash of everything the engine reads for one frame
    bake_frames(scene, frames, ...)    bake (or reuse) every frame; one report for all
    BakeRun                            the same, one step at a time (the modal operator drives it)
    plan_frames(scene, frames, ...)    the sequence's layout alone (a farm ships it to its machines)

Reuse. A frame's key is a sha256 over the triangles, albedos, every sun, the resolved Settings,
the grids it bakes (a sequence's layout, in place of the settings that chose them) and a
fingerprint of the engine's code (engine.cache.code_fingerprint). Equal
keys give the same volume, so a frame whose key equals one baked earlier in the same call takes
that LightVolume (no engine run) and only its files are written. Keys survive the call in
scene["lpv_frame_keys"] (JSON, {frame: key}): a frame whose stored key still matches, that is still
in the node group's sequence and whose files are on disk is kept as it is (nothing written); a
frame whose key matches another frame's stored key is read back from that frame's EXR files (every
cascade level; the frame's JSON sidecar lists the levels, formats.frame_files.frame_levels) and written
again. Below all that, the engine's own stage cache (pipeline.cache_directory, beside the
output files) gives back a finished volume whose inputs it has seen, in any session, even when the
scene's stored keys are gone, and the stages a frame shares with an earlier one (a moving sun
keeps the geometry volume): the frame's entry lists them ("reused_stages").

One grid per sequence. writeback keeps the frames of one sequence only while their grid is the
same. With explicit bounds (Object, Manual) every frame has the same grid anyway. With automatic
bounds (Lit Surfaces, Scene) each frame would fit its own box, so the engine plans the sequence
once (engine.sequence): each frame's region is found first (sequence.frame_region: Scene, the box
of its triangles; Lit Surfaces, the planner's box of the surfaces that exchange bounce light), and
plan_sequence sizes one grid (or one set of cascade levels, centred on the camera at the first
frame) for their union, with the backend that will run; every frame is baked with that layout
(bake(..., layout=)), whose decisions the report shows. When a sequence already exists and its
stored grid (scene["lpv_sequence_bounds"]) still holds the new frames with the auto rule's margin,
it is kept so the earlier frames stay in the sequence.

Nothing to bake. A frame with no light to bounce (planner.NothingToBake: every surface the sun
reaches is black; or extract finds no sun with any strength: a sun keyed to strength 0 at night,
or hidden) does not stop a sequence: the frame gets an all-black volume on the sequence's grid
(its entry's action is "empty", with the reason) and the report warns, naming the frames. A bake
of one frame raises the error instead, so the button shows it; bake on render writes the black
frame too (the render must not show the last frame's light).

Bake on render (render_pre): blender.render_bake."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import os
import time
from typing import Callable, Optional

import bpy
import numpy as np

from ..engine import BakeCancelled, LightVolume, planner, sequence, visibility
from ..engine.cache import content_key
from ..engine.grid import Grid
from ..engine.report import BakeReport
from ..engine.scene import SceneError
from ..engine.settings import TRANSPORT_LOOKUPS
from ..engine.volume import FORMAT_VERSION
from ..formats import frame_files
from . import extract, nodegroup, pipeline, writeback
from .properties import AUTOMATIC_BOUNDS

log = logging.getLogger(__name__)

# Bump when anything that changes a bake's result changes outside the engine's own files
# (extraction rules, how settings are resolved here).
KEY_VERSION = 3  # 3: a sequence's layout in the key, in place of the settings that chose it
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


# The Settings fields a layout decides: with a sequence's layout they do not change the result.
LAYOUT_FIELDS = ("bounds", "resolution", "cell_size", "bounds_rule", "focus_planes", "cascades", "cascade_centre")


def frame_key(job: pipeline.BakeJob) -> str:
    """Content hash of one frame's engine inputs: triangles, albedo, suns, every Settings field
    (bounds included; with a sequence's layout, its grids instead of the fields that chose them),
    the volume format version and the engine's code (engine.cache.content_key)."""
    scene = job.extraction.scene
    fields = dataclasses.asdict(job.settings)
    fields.pop("memory_budget_bytes", None)  # decides whether a bake may run, not what it computes
    if job.layout is not None:
        for name in LAYOUT_FIELDS:
            fields.pop(name)
        fields["layout"] = [grid.to_json() for grid in job.layout.levels]
    return content_key("frame", {"key_version": KEY_VERSION, "format": FORMAT_VERSION},
                       np.ascontiguousarray(scene.triangles, dtype=np.float32), np.ascontiguousarray(scene.albedo, dtype=np.float32),
                       scene.sun_parameters(), fields)


# --- what the file holds ----------------------------------------------------------------------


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
    return nodegroup.group_frames(writeback.existing(bpy.data.node_groups, writeback.NODE_GROUP_NAME))


def no_light(exc: BaseException) -> bool:
    """Whether a bake failed because the frame has no light to bounce: planner.NothingToBake, which
    the planner raises and extract.extract too (no sun lamp, or none with any strength)."""
    return isinstance(exc, planner.NothingToBake)


def empty_volume(levels: list[Grid], message: str, transport: str = "rays") -> LightVolume:
    """The all-black volume of a frame with nothing to bake, on every level of its layout, of the
    kind the transport bakes (so that it stays in the sequence): 'rays' and 'ordinates', 'visible'
    levels with no probe traced and empty planes; 'lpv', 'offset' levels of no intensity."""
    volumes = []
    for grid in levels:
        if TRANSPORT_LOOKUPS[transport] == "visible":
            dual = tuple(max(int(n) - 1, 1) for n in grid.shape_zyx)
            count = visibility.PLANES_PER_DUAL_CELL
            pieces = visibility.tracer_available()  # the pieces' pages, as visibility.analyse gives them
            volumes.append(LightVolume(grid, np.zeros((3, 9) + grid.shape_zyx, dtype=np.float32),
                                       probe_mask=np.zeros(grid.shape_zyx, dtype=bool), lookup="visible",
                                       planes=np.zeros((count, 4) + dual, dtype=np.float32),
                                       plane_visibility=np.zeros((count, 8) + dual, dtype=np.float32) if pieces else None,
                                       anchors=np.zeros((count, visibility.ANCHOR_WIDTH) + dual, dtype=np.float32) if pieces else None))
        else:
            volumes.append(LightVolume.from_intensity(grid, np.zeros((3, 4) + grid.shape_zyx, dtype=np.float32)))
    finest = volumes[0]
    finest.report = BakeReport.nothing_to_bake(finest.grid.to_json(), sum(g.cell_count for g in levels), message)
    finest.cascades = volumes[1:]
    return finest


# --- scene access --------------------------------------------------------------------------------


def _go_to(scene, frame: int, force: bool = False):
    """Move the scene to `frame` and evaluate it. At the current frame nothing is re-evaluated
    (unless `force`): a bake of the frame on screen bakes what is on screen, un-keyed edits included."""
    if force or scene.frame_current != frame or scene.frame_subframe != 0.0:
        scene.frame_set(frame)
    return extract.evaluated_depsgraph(scene)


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
                 on_frame: Optional[Callable[[dict], None]] = None, plan: Optional[sequence.SequencePlan] = None,
                 files_only: bool = False) -> None:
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
        # With automatic bounds: one layout for every frame (engine.sequence), made by the first step.
        self.sequence: Optional[sequence.SequencePlan] = None
        self.nothing: dict[int, str] = {}  # frames the planner found nothing to bake in, and why
        self._object_names: list[str] = []  # of the last frame read: a frame without light keeps their materials' light
        # Frames with nothing to bake get a black volume (module docstring); a one-frame bake raises.
        self.black_when_nothing = len(self.frames) > 1
        self.last_report: Optional[dict] = None
        # What the last-bake box shows while no frame of this run has been written (every frame
        # up to date): the report of the bake that is in the file.
        self.previous_report: dict = _stored_json_text(scene.lpv.last_report)
        self.started = time.perf_counter()
        self._progress_so_far = 0.0  # the most progress reported (_report_progress)
        self.index = 0
        self.pending: Optional[_Pending] = None
        self.done = False
        self.warnings: list[str] = []
        self._prepared = False
        self.force_frame_set = False  # bake on render: evaluate the frame as the render will
        # A farm's chunk: the layout planned once for the whole shot (automatic bounds), and
        # files-only runs (nothing saved), where a frame whose files on disk carry its key in their
        # sidecar is current whatever the .blend holds (_files_current).
        self.plan = plan
        self.files_only = files_only

    # The sequence's layout (automatic bounds): from the union of the grid frames' regions, or the
    # stored grid.
    def _resolve_bounds(self) -> None:
        self._prepared = True
        if "bounds" in self.overrides or self.scene.lpv.bounds_mode not in AUTOMATIC_BOUNDS:
            return
        if self.plan is not None:
            self.sequence = self.plan
            return
        regions: dict[int, sequence.FrameRegion] = {}
        boxes = []
        first = None  # the first grid frame's job: its camera centres cascades, its settings size the grid
        for number, frame in enumerate(self.grid_frames):
            self._check_cancel()
            self._report_progress(f"planning the grid: frame {frame} ({number + 1}/{len(self.grid_frames)})", 0.0)
            try:
                job = pipeline.prepare(self.scene, _go_to(self.scene, frame, self.force_frame_set), self.overrides or None)
            except SceneError as exc:
                if not (self.black_when_nothing and no_light(exc)):
                    raise
                self.nothing[frame] = str(exc)
                continue
            first = first or job
            self._object_names = job.extraction.object_names
            boxes.append(job.extraction.scene.bounds())
            try:
                regions[frame] = sequence.frame_region(job.extraction.scene, job.settings)
            except planner.NothingToBake as exc:
                if not self.black_when_nothing:
                    raise
                self.nothing[frame] = str(exc)
        box = None
        if not regions:
            if len(self.frames) == 1 and self.black_when_nothing and boxes:  # bake on render: a black frame
                box = (np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0))
            elif len(self.frames) == 1 and self.black_when_nothing and self._known_grid() is not None:
                self.sequence = sequence.SequencePlan.of_grid(self._known_grid())  # the sequence's grid in the file
                return
            else:
                first_frame = min(self.nothing)
                raise planner.NothingToBake(f"nothing to bake on frames {sequence.frame_ranges(self.nothing)} "
                                            f"(frame {first_frame}: {self.nothing[first_frame]})")
        stored = _stored_json(self.scene, BOUNDS_PROPERTY, None)
        others = sorted(set(_sequence_frames()) - set(self.frames))
        kept = None
        if stored and others and "grid" in stored:
            kept = sequence.KeptGrid(Grid.from_json(stored["grid"]), stored.get("sizing"), others)
        settings = pipeline.with_decided_transport(first.settings)  # decided on the worker thread, where the GPU lives
        self.sequence = sequence.plan_sequence(regions, self.grid_frames, settings, first.extraction.scene,
                                               pipeline.backend_name(settings), kept, settings.cascade_centre, box)

    def _prepare_frame(self, frame: int) -> pipeline.BakeJob:
        """The frame's job, with the sequence's layout."""
        job = pipeline.prepare(self.scene, _go_to(self.scene, frame, self.force_frame_set), self.overrides or None)
        if self.sequence is not None and job.settings.bounds is None:
            job.layout = self.sequence.layout(frame)
        self._object_names = job.extraction.object_names
        return job

    def _check_cancel(self) -> None:
        if self.should_cancel is not None and self.should_cancel():
            raise BakeCancelled(f"the bake was cancelled after {len(self.entries)} of {len(self.frames)} frames")

    def _report_progress(self, label: str, fraction: float) -> None:
        if self.progress is not None:
            # Never backwards: the engine's stages may report a little less than before.
            self._progress_so_far = max(self._progress_so_far, min(1.0, (self.index + fraction) / len(self.frames)))
            self.progress(label, self._progress_so_far)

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
        try:
            job = self._prepare_frame(frame)
        except SceneError as exc:
            grid = self._known_grid() if self.black_when_nothing and no_light(exc) else None
            if grid is None:
                raise
            self._start_without_light(frame, str(exc), grid)
            return
        key = frame_key(job)
        started = time.perf_counter()
        if self._is_current(frame, key) or (self.files_only and self._files_current(frame, key)):
            self._done(frame, {"frame": frame, "action": "kept", "key": key, "seconds": 0.0})
            return
        if frame in self.nothing:
            self._write_empty(job, key, self.nothing[frame], started)
            return
        if key in self.volumes:
            source, volume = self.volumes[key]
            self._write(job, key, volume, {"action": "reused", "from_frame": source}, started)
            return
        source = next((f for f, k in self.keys.items() if k == key and f != frame and self._files_exist(f)), None)
        if source is not None:
            volume = self._read_back(source, job)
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
        try:
            volume = pending.future.result()
        except planner.NothingToBake as exc:
            if not self.black_when_nothing:
                raise
            self._write_empty(pending.job, pending.key, str(exc), pending.started)
            return
        self.volumes[pending.key] = (pending.frame, volume)
        self._write(pending.job, pending.key, volume, {"action": "baked", "reused_stages": list(volume.report.reused)},
                    pending.started)

    def _write_empty(self, job, key: str, message: str, started: float, grid: Optional[Grid] = None) -> None:
        levels = [grid] if grid is not None else self._levels(job)
        log.warning("LPV: frame %d has nothing to bake (%s); its light volume is black", job.frame, message)
        source = job.settings if job.settings is not None else self.scene.lpv
        transport = pipeline.transport_name(source.transport, source.backend)
        self._write(job, key, empty_volume(levels, message, transport), {"action": "empty", "reason": message}, started)

    def _levels(self, job) -> list[Grid]:
        """The grids the job bakes: its layout's, else those the planner decides for its explicit
        bounds (with the backend that runs)."""
        if job.layout is not None:
            return list(job.layout.levels)
        settings = pipeline.with_decided_transport(job.settings)  # as the bake decides it: the grid depends on it
        return planner.volume_layout(job.extraction.scene, settings, pipeline.backend_name(settings)).levels

    def _start_without_light(self, frame: int, message: str, grid: Grid) -> None:
        """A frame whose extraction found no light (no sun with any strength): a black volume on
        `grid`, keyed by the message and the grid (nothing else of the frame can change it)."""
        started = time.perf_counter()
        key = _no_light_key(message, grid)
        if self._is_current(frame, key):
            self._done(frame, {"frame": frame, "action": "kept", "key": key, "seconds": 0.0})
            return
        extraction = extract.Extraction(scene=None, object_names=list(self._object_names), triangle_count=0,
                                        bounds=(np.zeros(3), np.zeros(3)), sun_names=[], warnings=[])
        layout = self.sequence.layout(frame) if self.sequence is not None else None
        job = pipeline.BakeJob(self.scene.name, frame, extraction, None, None, layout)
        self._write_empty(job, key, message, started, grid)

    def _known_grid(self) -> Optional[Grid]:
        """The grid a frame without light shares: the sequence's (automatic bounds), else that of
        the last frame this run wrote, else that of the sequence in the file."""
        if self.sequence is not None:
            return self.sequence.grid
        if self.last_report and self.last_report.get("grid"):
            return Grid.from_json(self.last_report["grid"])
        group = writeback.existing(bpy.data.node_groups, writeback.NODE_GROUP_NAME)
        if group is not None and "lpv_dims" in group:
            return Grid(tuple(group["lpv_grid_origin"]), float(group["lpv_cell_size"]), tuple(int(n) for n in group["lpv_dims"]))
        return None

    def _write(self, job, key: str, volume: LightVolume, entry: dict, started: float) -> None:
        # write_back's sequence logic is by frame number; the job's frame is the scene's frame.
        report = pipeline.finish(self.scene, job, volume, frame_key=key,
                                 same_as=entry["from_frame"] if entry["action"] == "reused" else None)
        self.last_report = report
        in_sequence = set(report.get("write_back", {}).get("frames_in_sequence", [job.frame]))
        if self.keys and not set(self.keys) <= in_sequence:
            dropped = sorted(set(self.keys) - in_sequence)
            self.warnings.append(f"the grid changed: frames {sequence.frame_ranges(dropped)} are no longer in the sequence")
        self.keys = {f: k for f, k in self.keys.items() if f in in_sequence}
        self.keys[job.frame] = key
        _store_keys(self.scene, self.keys)
        if self.sequence is not None and not self.sequence.cascaded and self.sequence.sizing is not None:
            self.scene[BOUNDS_PROPERTY] = json.dumps({"bounds": [list(b) for b in self.sequence.bounds],
                                                       "grid": self.sequence.grid.to_json(), "sizing": self.sequence.sizing})
        self._done(job.frame, {"frame": job.frame, **entry, "key": key, "seconds": time.perf_counter() - started,
                               "engine_seconds": volume.report.total_seconds if entry["action"] == "baked" else 0.0})

    def _done(self, frame: int, entry: dict) -> None:
        self.entries.append(entry)
        self.index += 1
        self._report_progress(f"frame {frame}", 0.0)
        if self.on_frame is not None:
            self.on_frame(entry)

    def _is_current(self, frame: int, key: str) -> bool:
        return self.keys.get(frame) == key and frame in _sequence_frames() and self._files_exist(frame)

    def _files_exist(self, frame: int, any_generation: bool = False) -> bool:
        """Whether every file of the frame is on disk: every level's images (the levels its
        sidecar, frame_files.levels_file_name, lists), the sidecar itself and the OpenVDB file (of
        the Volume object's generation, or with any_generation of any: another process's). A
        frame without a readable sidecar counts as missing: its levels are unknown."""
        directory = writeback.output_directory(self.scene)
        levels = frame_files.frame_levels(directory, frame)
        if levels is None:
            return False
        if any_generation:
            vdb_there = bool(frame_files.frame_vdb_files(directory, frame))
        else:
            data = writeback.existing(bpy.data.volumes, writeback.VOLUME_OBJECT_NAME)
            generation = int(data.get("lpv_generation", 0)) if data is not None else 0
            vdb_there = os.path.isfile(os.path.join(directory, frame_files.vdb_file_name(frame, generation)))
        return vdb_there and all(os.path.isfile(path) for level in levels for path in level.paths.values())

    def _files_current(self, frame: int, key: str) -> bool:
        """Whether the frame's files on disk were written for `key` (their sidecar says so) and are
        all there, an OpenVDB file of any generation included."""
        return (frame_files.stored_frame_key(writeback.output_directory(self.scene), frame) == key
                and self._files_exist(frame, any_generation=True))

    def _read_back(self, frame: int, job: pipeline.BakeJob) -> Optional[LightVolume]:
        """The volume of an earlier bake of `frame` from its files, every cascade level as it was
        written (radiance SH, probe mask, planes, lookup: formats.frame_files.read_level), for a
        frame whose key is the same. The levels, their grids and layouts come from the frame's
        sidecar (frame_files.frame_levels), written in the same transaction as its images, so
        they describe the files whatever the node group says now. They must still be the levels
        this job bakes (_levels), with the lookup of its transport: files written since under the
        same key by something that does not store keys (the live preview, at its own resolution)
        are then not taken for the bake."""
        settings = job.settings
        try:
            directory = writeback.output_directory(self.scene)
            levels = frame_files.frame_levels(directory, frame)
            if levels is None:
                raise ValueError("its levels file is missing or unreadable")
            expected = self._levels(job)
            if len(levels) != len(expected) or not all(nodegroup.same_grid(a.grid, b) for a, b in zip(levels, expected)):
                raise ValueError(f"its files hold {len(levels)} level(s) on other grids than the {len(expected)} these settings bake")
            transport = pipeline.transport_name(settings.transport, settings.backend)
            wanted = TRANSPORT_LOOKUPS[transport]
            if any(level.lookup != wanted for level in levels):
                raise ValueError(f"its files hold {levels[0].lookup} levels, the {transport} transport bakes {wanted} ones")
            volumes = [frame_files.read_level(level) for level in levels]
        except Exception as exc:  # unreadable files: bake instead
            log.warning("LPV: could not read back frame %d (%s); baking it", frame, exc)
            return None
        finest = volumes[0]
        finest.cascades = volumes[1:]
        finest.report = BakeReport.read_back([(v.grid.to_json(), v.grid.cell_count) for v in volumes], frame,
                                             settings.iterations, settings.rsm_size)
        finest.report.transport = transport
        return finest

    def _finish_run(self) -> None:
        _active.discard(id(self))
        self._restore_frame()
        self._store_report()
        self.done = True

    @property
    def report(self) -> dict:
        counts = {action: sum(1 for e in self.entries if e["action"] == action) for action in ("baked", "reused", "kept", "empty")}
        total = len(self.frames)
        cached = sum(1 for e in self.entries if e.get("reused_stages") == ["volume"])
        parts = [f"{counts['baked']} baked" + (f" ({cached} from the stage cache)" if cached else ""), f"{counts['reused']} reused"]
        if counts["kept"]:
            parts.append(f"{counts['kept']} already up to date")
        if counts["empty"]:
            parts.append(f"{counts['empty']} with nothing to bake")
        summary = f"{total} frame{'s' if total != 1 else ''}: " + ", ".join(parts)
        if len(self.entries) < total:
            summary += f" ({total - len(self.entries)} not done)"
        base = dict(self.last_report or self.previous_report or {})
        base.update({
            "frames": self.entries,
            "frames_requested": self.frames,
            "totals": {**counts, "frames": total, "seconds": time.perf_counter() - self.started},
            "summary": summary,
            "sequence_bounds": [list(b) for b in self.sequence.bounds] if self.sequence is not None else None,
        })
        empty: dict[str, list[int]] = {}
        for entry in self.entries:
            if entry["action"] == "empty":
                empty.setdefault(entry["reason"], []).append(entry["frame"])
        nothing = [f"nothing to bake on frame{'s' if len(f) > 1 else ''} {sequence.frame_ranges(f)} ({reason}): "
                   f"{'their light volumes are' if len(f) > 1 else 'its light volume is'} black" for reason, f in empty.items()]
        base["warnings"] = [w for w in base.get("warnings", []) if not w.startswith("nothing to bake on frame")] + self.warnings + nothing
        return base

    def _store_report(self) -> None:
        self.scene.lpv.last_report = json.dumps(pipeline._jsonable(self.report))


def _no_light_key(message: str, grid: Grid) -> str:
    """The key of a frame without light: its black volume depends on nothing but the grid."""
    return content_key("no-light", {"key_version": KEY_VERSION, "message": message}, grid.to_json())


def bake_frames(scene, frames, overrides: Optional[dict] = None, progress: Optional[ProgressFn] = None,
                should_cancel: Optional[Callable[[], bool]] = None, grid_frames=None, on_frame=None, plan=None,
                files_only: bool = False) -> dict:
    """Bake every frame in `frames` into the sequence, synchronously; see the module docstring.
    progress(f"frame {frame}", fraction of all frames) is called (from the engine's thread while
    the engine runs). `grid_frames`: more frames whose boxes the sequence's grid must hold (Scene
    bounds), so that separately baked sub-ranges share a grid. Returns the report, also kept in
    scene.lpv.last_report. Raises BakeCancelled (frames already written stay) or the failure."""
    return BakeRun(scene, frames, overrides, progress, should_cancel, grid_frames, on_frame, plan, files_only).run()


def plan_frames(scene, frames, overrides: Optional[dict] = None, grid_frames=None,
                progress: Optional[ProgressFn] = None) -> Optional[sequence.SequencePlan]:
    """The layout a bake of `frames` would fill, planned without baking: a farm plans once and
    ships the plan to every machine (BakeRun's plan). None with explicit bounds, where every
    machine plans the same grid by itself."""
    run = BakeRun(scene, frames, overrides, progress, grid_frames=grid_frames)
    try:
        run._resolve_bounds()
    finally:
        run._restore_frame()
    return run.sequence

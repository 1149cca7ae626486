"""Auto-update: re-bake a quick preview when something that changes the light changes, then refine.

    depsgraph_update_post  ->  _on_depsgraph_update(scene, depsgraph)
        With scene.lpv.auto_update on, compares a cheap signature of everything the bake reads
        (scene_signature) with the one of the last bake. A different signature marks the scene
        dirty, cancels a refinement in flight and arms the timer; an equal one (renaming or
        selecting an object, the render resolution, the write-back's own datablocks) does nothing.
    bpy.app.timers          ->  _tick()
        One timer for every scene. While updates keep arriving it waits (DEBOUNCE seconds after
        the last one), then bakes refinement_steps(scene.lpv)[0] (the preview settings), writes it
        back, and on the following ticks bakes the next steps, each written back, until the final
        settings of scene.lpv are reached. A new change stops the refinement (the engine is
        cancelled between stages) and the next bake starts from the preview again.

The engine runs on pipeline's worker thread; the main thread only reads the scene (extraction, once
per change: refinement steps reuse it) and writes each result back, so the UI blocks for no longer
than one preview bake's extraction plus write-back, whatever the final settings cost.

Neither the handler nor the timer ever raises: a failure is logged, kept as the scene's auto-update
state ('error', with a one-line message) and in scene.lpv.last_report, and the file is left as it
was (pipeline.prepare changes nothing, writeback.write_back is transactional).

Tests call _on_depsgraph_update (through real depsgraph updates: bpy.context.view_layer.update()
runs the registered handler) and _tick directly: the bpy module has no event loop, so a registered
timer never fires by itself there.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
import zlib
from typing import Any, Optional

import bpy
import numpy as np
from bpy.app.handlers import persistent

from .. import preview_schedule
from ..engine import BakeCancelled
from . import camera, extract, frames, marks, pipeline, writeback

log = logging.getLogger(__name__)

DEBOUNCE = 0.25  # seconds without a light-changing update before the preview bake starts
POLL = 0.02  # seconds between looks at a bake running on the worker thread
REFINE_DELAY = 0.1  # seconds between one refinement's write-back and the next bake (a redraw)

# scene.lpv fields that do not change what a bake computes: the report is the write-back's own
# output (it must not re-trigger), auto_update is the switch itself.
IGNORED_SETTINGS = {"rna_type", "name", "last_report", "auto_update"}
# Object types the bake never reads (a camera changes with the render resolution).
IGNORED_OBJECT_TYPES = {"CAMERA", "SPEAKER", "LIGHT_PROBE", "ARMATURE", "LATTICE", "GPENCIL", "GREASEPENCIL"}
MESH_LIKE_TYPES = {"CURVE", "SURFACE", "FONT", "META", "CURVES", "POINTCLOUD", "VOLUME"}


# --- refinement schedule ------------------------------------------------------------------------


def refinement_steps(lpv_settings) -> list[dict]:
    """preview_schedule.refinement_steps for scene.lpv, with the transport its bake runs."""
    transport = pipeline.transport_name(getattr(lpv_settings, "transport", "lpv"), getattr(lpv_settings, "backend", "auto"))
    return preview_schedule.refinement_steps(lpv_settings, transport)


# --- signature ----------------------------------------------------------------------------------


def _uid(id_block) -> int:
    return id_block.session_uid


def _is_ours(id_block) -> bool:
    try:
        return bool(id_block.get(marks.MARKER, False))
    except (TypeError, AttributeError, ReferenceError):
        return False


def _rounded(values) -> tuple:
    # Exact floats: equal inputs evaluate to equal floats, and a value set back is equal again.
    return tuple(values)


def _matrix_key(matrix) -> tuple:
    return (*matrix[0], *matrix[1], *matrix[2], *matrix[3])


def _material_key(material) -> tuple:
    """What extract.py reads of a material: the viewport colour, the surface shader and its colour
    (its default, or the image texture that feeds it)."""
    if material is None:
        return (None,)
    key: list[Any] = [_uid(material), _rounded(material.diffuse_color)]
    tree = material.node_tree
    shader = extract.surface_shader(tree) if tree is not None else None
    if shader is None:
        return tuple(key)
    key.append(shader.bl_idname)
    colour_input = extract.SHADER_COLOUR_INPUTS.get(shader.bl_idname)
    if colour_input is None:
        return tuple(key)
    socket = shader.inputs[colour_input]
    key.append(_rounded(socket.default_value))
    source = extract.upstream_node(socket)
    if source is not None:
        key.append(source.bl_idname)
        image = getattr(source, "image", None)
        if image is not None:
            key.append((_uid(image), image.filepath, tuple(image.size), image.is_dirty, image.colorspace_settings.name))
    return tuple(key)


def _settings_key(lpv_settings) -> tuple:
    values = []
    for prop in lpv_settings.bl_rna.properties:
        name = prop.identifier
        if name in IGNORED_SETTINGS:
            continue
        value = getattr(lpv_settings, name)
        if prop.type == "POINTER":
            value = _uid(value) if value is not None else None
        elif getattr(prop, "is_array", False):
            value = _rounded(value)
        values.append((name, value))
    return tuple(values)


class _GeometryCache:
    """Content hashes of evaluated meshes, per object. A hash is recomputed only for objects the
    depsgraph reports with a geometry update (or whose vertex/face counts changed); the hash, not
    the flag, decides, so an update that leaves the vertices where they were is no change."""

    def __init__(self) -> None:
        self._hashes: dict[int, tuple] = {}

    def key(self, obj_eval, force: bool) -> tuple:
        uid = _uid(obj_eval.original)
        mesh = obj_eval.data
        counts = (len(mesh.vertices), len(mesh.polygons), len(mesh.loops))
        cached = self._hashes.get(uid)
        if cached is None or force or cached[0] != counts:
            positions = np.empty(counts[0] * 3, dtype=np.float32)
            mesh.vertices.foreach_get("co", positions)
            cached = self._hashes[uid] = (counts, zlib.crc32(positions.tobytes()))
        return cached

    def forget_except(self, alive: set) -> None:
        for uid in [u for u in self._hashes if u not in alive]:
            del self._hashes[uid]


def _geometry_updated(depsgraph) -> set:
    """session_uids of the original IDs the depsgraph reports with a geometry update."""
    updated = set()
    for update in depsgraph.updates:
        if update.is_updated_geometry:
            try:
                updated.add(_uid(update.id.original))
            except (AttributeError, ReferenceError):
                pass
    return updated


# Per scene, per object: a counter bumped at each reported geometry update of a curve, text, ...
_geometry_generations: dict[int, dict[int, int]] = {}


def scene_signature(scene, depsgraph, geometry: Optional[_GeometryCache] = None, geometry_updated: Optional[set] = None) -> int:
    """A hash of everything the bake reads: scene.lpv's settings, every sun's matrix, strength and
    colour, every other object's matrix, visibility and exclusion, mesh geometry (counts and a
    content hash, see _GeometryCache) and material colours (skipping the write-back's inserted
    nodes). Not the frame number: a frame change that moves nothing changes no light, and one that
    does shows in the matrices or the geometry. Object names are not in it (renaming changes nothing), nor selection,
    the active object, cameras, render settings, or anything the write-back creates (the datablocks
    it marks with writeback.MARKER)."""
    geometry = geometry if geometry is not None else _GeometryCache()
    geometry_updated = geometry_updated if geometry_updated is not None else set()
    lpv_settings = scene.lpv
    entries = []
    materials: dict[int, tuple] = {}  # material key by pointer, once per call (shared materials)

    def slots_key(original) -> tuple:
        keys = []
        for slot in original.material_slots:
            material = slot.material
            pointer = material.as_pointer() if material is not None else 0
            if pointer not in materials:
                materials[pointer] = _material_key(material)
            keys.append(materials[pointer])
        return tuple(keys)

    generation: dict[int, int] = _geometry_generations.setdefault(_uid(scene), {})
    alive = set()
    for obj in depsgraph.objects:
        original = obj.original
        if obj.type in IGNORED_OBJECT_TYPES or _is_ours(original):
            continue
        uid = _uid(original)
        alive.add(uid)
        entry: list[Any] = [uid, obj.type, _matrix_key(obj.matrix_world), original.hide_render, getattr(original, "lpv_exclude", False)]
        if obj.type == "LIGHT":
            light = obj.data
            if light.type != "SUN":
                continue  # the bake reads suns only
            entry += [light.type, light.energy, _rounded(light.color)]
        elif obj.type == "MESH":
            data_uid = _uid(original.data) if original.data is not None else None
            force = uid in geometry_updated or data_uid in geometry_updated
            entry.append(geometry.key(obj, force))
            entry.append(slots_key(original))
        elif obj.type in MESH_LIKE_TYPES:
            # No cheap content hash for these: a reported geometry update counts as a change.
            if uid in geometry_updated:
                generation[uid] = generation.get(uid, 0) + 1
            entry.append(generation.get(uid, 0))
            entry.append(slots_key(original))
        elif obj.type == "EMPTY":
            collection = original.instance_collection
            entry += [original.instance_type, _uid(collection) if collection is not None else None,
                      original.empty_display_size]
        entries.append(tuple(entry))
    geometry.forget_except(alive)
    entries.sort(key=lambda e: e[0])
    return hash((_settings_key(lpv_settings), tuple(entries), _camera_key(scene, depsgraph)))


def _camera_key(scene, depsgraph):
    """Cameras are ignored, except with Lit Surfaces limited to the camera: then its frustum is
    part of what the bake reads (or the error that there is no camera)."""
    lpv_settings = scene.lpv
    if lpv_settings.bounds_mode != "LIT" or not lpv_settings.limit_to_camera:
        return None
    try:
        return camera.camera_focus_planes(scene, depsgraph)
    except ValueError as exc:
        return str(exc)



# --- per-scene state ----------------------------------------------------------------------------


@dataclasses.dataclass
class PreviewState:
    """Where auto-update stands for one scene. `state` is one of
    'waiting' (a change arrived, the debounce runs), 'baking' (the preview is being baked),
    'refining' (a refinement step is being baked), 'done' (the final settings are written back),
    'error' (the last bake failed; `message` says why; the next change tries again)."""

    state: str = "waiting"
    message: str = ""
    signature: Optional[int] = None  # of the scene as the last update showed it
    baked: Optional[int] = None  # of the scene the current (or last) bake is for
    pending: bool = False  # a change arrived that no bake has started for yet
    before_change: str = "done"  # the state a pending change interrupted
    last_change: float = 0.0  # _clock() of that change
    steps: list = dataclasses.field(default_factory=list)
    step: int = 0  # index into steps of the bake running now or to run next
    job: Optional[pipeline.BakeJob] = None  # the preview's job: refinement steps reuse its extraction
    future: Any = None
    running_job: Optional[pipeline.BakeJob] = None
    running_step: Optional[dict] = None
    cancel: Optional[threading.Event] = None
    not_before: float = 0.0  # the next refinement starts no earlier than this
    geometry: _GeometryCache = dataclasses.field(default_factory=_GeometryCache)
    # What was baked, oldest first: dicts of the step's overrides (tests and the log read it).
    history: list = dataclasses.field(default_factory=list)
    main_thread_seconds: list = dataclasses.field(default_factory=list)  # per bake: prepare + write-back

    def describe(self) -> str:
        if self.state == "refining" and self.steps:
            return f"refining {self.step + 1}/{len(self.steps)}"
        if self.state == "error":
            return f"error: {self.message}"
        return self.state


_states: dict[int, PreviewState] = {}
_writing_back = False  # set while our own write-back runs: its updates are not changes


def _clock() -> float:
    return time.monotonic()


def state_of(scene) -> Optional[PreviewState]:
    """The scene's auto-update state, None when auto-update has not seen a change yet."""
    try:
        return _states.get(_uid(scene))
    except ReferenceError:
        return None


def _scene_by_uid(uid: int):
    for scene in bpy.data.scenes:
        if _uid(scene) == uid:
            return scene
    return None


# --- the handler --------------------------------------------------------------------------------


def _only_ours(depsgraph) -> bool:
    """True when every ID in the update is one the write-back created (a fast exit; the signature
    is the real test)."""
    updates = list(depsgraph.updates)
    if not updates:
        return False  # no list (e.g. a full re-evaluation): look at the signature
    for update in updates:
        try:
            if not _is_ours(update.id.original):
                return False
        except (AttributeError, ReferenceError):
            return False
    return True


def _has_bake() -> bool:
    return writeback.NODE_GROUP_NAME in bpy.data.node_groups


def note_change(scene, depsgraph, first_sight_bakes: Optional[bool] = None) -> bool:
    """Compare the scene's signature with the last bake's and mark it dirty when it differs.
    Returns whether it did. The handler's body; also what the settings' message-bus callback runs.

    The first update auto-update sees in a scene (after a file load, or the first after turning it
    on) has no last bake to compare with: it bakes when the file holds no LPV bake, and otherwise
    only takes the scene as it is as the reference, so opening a file never replaces its final bake
    with a preview (`first_sight_bakes` overrides that; a settings edit in the UI always bakes)."""
    settings = getattr(scene, "lpv", None)
    if settings is None:
        return False
    uid = _uid(scene)
    if not settings.auto_update:
        _drop(uid)
        return False
    if _writing_back or _only_ours(depsgraph):
        return False
    state = _states.get(uid)
    first_sight = state is None
    if first_sight:
        state = _states[uid] = PreviewState()
    signature = scene_signature(scene, depsgraph, state.geometry, _geometry_updated(depsgraph))
    if first_sight and not (first_sight_bakes if first_sight_bakes is not None else not _has_bake()):
        state.signature = state.baked = signature
        state.state = "done"
        return False
    if signature == state.signature:
        return False
    state.signature = signature
    if state.pending and signature == state.baked:
        # Changed and changed back before a bake started (a frame stepped and restored, an edit
        # undone): what is written back is right; carry on where the change interrupted.
        state.pending = False
        state.state = "refining" if state.before_change in ("baking", "refining") else state.before_change
        _arm_timer()
        return False
    if not state.pending:
        state.before_change = state.state
    state.pending = True
    state.last_change = _clock()
    state.state = "waiting"
    state.message = ""
    if state.cancel is not None:
        state.cancel.set()  # stop the refinement in flight; its result is thrown away
    _arm_timer()
    return True


@persistent
def _on_depsgraph_update(scene, depsgraph=None) -> None:
    try:
        if depsgraph is None:
            depsgraph = bpy.context.evaluated_depsgraph_get()
        note_change(scene, depsgraph)
    except Exception as exc:  # a handler must never raise
        log.error("LPV auto-update: could not check the change", exc_info=exc)


def _on_settings_changed(*_args) -> None:
    """Message-bus callback for scene.lpv and object.lpv_exclude (the UI's edits of the add-on's own
    properties; edited from Python they send no depsgraph update in the bpy module): the same check
    as the handler."""
    try:
        scene = bpy.context.scene
        if scene is not None and getattr(scene, "lpv", None) is not None and scene.lpv.auto_update:
            note_change(scene, bpy.context.evaluated_depsgraph_get(), first_sight_bakes=True)
    except Exception as exc:
        log.error("LPV auto-update: could not check the settings change", exc_info=exc)


def _arm_timer() -> None:
    """One timer for all scenes: register it when it is not registered; when it is, it re-arms
    itself (it returns how long to wait for the debounce), so bursts never stack timers."""
    if not bpy.app.timers.is_registered(_tick):
        bpy.app.timers.register(_tick, first_interval=DEBOUNCE)


# --- the timer ----------------------------------------------------------------------------------


def _tick() -> Optional[float]:
    """The timer callback: advances every scene's auto-update; returns seconds until it wants to run
    again, None when nothing is left to do. Never raises."""
    try:
        now = _clock()
        intervals = []
        for uid in list(_states):
            interval = _advance(uid, now)
            if interval is not None:
                intervals.append(interval)
        return max(min(intervals), 0.0) if intervals else None
    except Exception as exc:
        log.error("LPV auto-update timer failed", exc_info=exc)
        return None


def _advance(uid: int, now: float) -> Optional[float]:
    state = _states.get(uid)
    scene = _scene_by_uid(uid)
    if scene is None or getattr(scene, "lpv", None) is None or not scene.lpv.auto_update:
        _drop(uid)
        return None
    try:
        if state.future is not None:
            if not state.future.done():
                return POLL
            _collect(scene, state, now)
        if state.pending:
            wait = DEBOUNCE - (now - state.last_change)
            if wait > 0.0:
                return wait
            if frames.baking():
                return DEBOUNCE  # the Bake LPV button's result must not be overwritten by a preview
            _start_preview(scene, state)
            return POLL
        if state.state == "refining" and state.step < len(state.steps):
            if now < state.not_before:
                return state.not_before - now
            if frames.baking():
                return DEBOUNCE
            _start_step(state)
            return POLL
        return None
    except Exception as exc:
        _fail(scene, state, exc)
        return None


def _start_preview(scene, state: PreviewState) -> None:
    state.pending = False
    state.baked = state.signature
    state.steps = refinement_steps(scene.lpv)
    state.step = 0
    state.state = "baking"
    started = time.perf_counter()
    state.job = pipeline.prepare(scene, extract.evaluated_depsgraph(scene), overrides=dict(state.steps[0]))
    state.main_thread_seconds.append(time.perf_counter() - started)
    _submit(state, state.job)


def _start_step(state: PreviewState) -> None:
    overrides = state.steps[state.step]
    settings = dataclasses.replace(state.job.settings, **overrides)
    _submit(state, dataclasses.replace(state.job, settings=settings))


def _submit(state: PreviewState, job) -> None:
    state.cancel = threading.Event()
    state.running_step = dict(state.steps[state.step])
    state.running_job = job
    state.future = pipeline.run_engine(job, None, state.cancel.is_set)


def _collect(scene, state: PreviewState, now: float) -> None:
    """A bake on the worker thread has finished: write it back, unless a change made it stale."""
    future, job, step, cancel = state.future, state.running_job, state.running_step, state.cancel
    state.future = state.running_job = state.running_step = state.cancel = None
    try:
        volume = future.result()
    except BakeCancelled:
        return  # a new change stopped it; the next bake starts from the preview
    if cancel.is_set() or state.pending:
        return  # finished just as a change arrived: stale, not written
    started = time.perf_counter()
    # The VDB (the Volume object, a display aid) is written by the last step only: it is the
    # write-back's costliest part and the lighting is in the images.
    _write_back(scene, job, volume, f"{state.step + 1}/{len(state.steps)}", write_volume=state.step + 1 == len(state.steps))
    state.main_thread_seconds.append(time.perf_counter() - started)
    state.history.append(step)
    state.step += 1
    if state.step < len(state.steps):
        state.state = "refining"
        state.not_before = now + REFINE_DELAY
    else:
        state.state = "done"
        state.job = None  # the extraction is not needed any more


def _write_back(scene, job, volume, step_text: str, write_volume: bool = True) -> None:
    global _writing_back
    _writing_back = True
    try:
        report = pipeline.finish(scene, job, volume, write_volume=write_volume)
        report["auto_update_step"] = step_text
        scene.lpv.last_report = json.dumps(pipeline._jsonable(report))
        _refresh_viewport()
    finally:
        _writing_back = False


def _refresh_viewport() -> None:
    """Make Material Preview and Rendered viewports show the new light.

    write_back loads each frame's atlases into new image datablocks (check_existing=False) and
    remaps the old images' users to them (the node group is kept when its grid, frames and
    intensity are unchanged, else rebuilt) and re-inserts it into the materials; those are depsgraph ID updates, so EEVEE re-syncs the
    materials (and frees the old
    GPU textures with the removed images) and Cycles' viewport restarts. A new image datablock has
    no cached pixels, so nothing stale can be drawn; an image that has cached pixels anyway (the
    EXR files are rewritten in place under the same names) is reloaded, and every image is tagged
    for the depsgraph. Finally the 3D views are tagged for a redraw, which the timer alone does
    not cause."""
    for image in [i for i in bpy.data.images if marks.is_ours(i)]:  # every cascade level's
        if image.has_data:
            image.reload()
        image.update_tag()
    window_manager = getattr(bpy.context, "window_manager", None)
    for window in getattr(window_manager, "windows", []):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def _fail(scene, state: PreviewState, exc: BaseException) -> None:
    """Record a failed preview: the log, the scene's report and the state; never raises."""
    state.state = "error"
    state.message = pipeline.one_line(exc)
    state.pending = False
    state.job = None
    if state.cancel is not None:
        state.cancel.set()
    state.future = state.running_job = state.running_step = state.cancel = None
    log.error("LPV auto-update failed: %s", state.message, exc_info=exc)
    try:
        scene.lpv.last_report = json.dumps({"auto_update": "error", "error": state.message})
    except Exception:  # the scene itself may be gone
        pass


def _drop(uid: int) -> None:
    state = _states.pop(uid, None)
    _geometry_generations.pop(uid, None)
    if state is not None and state.cancel is not None:
        state.cancel.set()


def reset() -> None:
    """Forget every scene's state and stop bakes in flight (file load, unregister)."""
    for uid in list(_states):
        _drop(uid)
    _geometry_generations.clear()


# --- registration -------------------------------------------------------------------------------


_msgbus_owner = object()


def _subscribe_settings() -> None:
    from .properties import LPV_SceneSettings

    bpy.msgbus.clear_by_owner(_msgbus_owner)
    # One subscription per setting: the report (written by every bake) is not a change.
    for prop in LPV_SceneSettings.bl_rna.properties:
        if prop.identifier in IGNORED_SETTINGS - {"auto_update"}:
            continue
        bpy.msgbus.subscribe_rna(key=(LPV_SceneSettings, prop.identifier), owner=_msgbus_owner, args=(), notify=_on_settings_changed)
    bpy.msgbus.subscribe_rna(key=(bpy.types.Object, "lpv_exclude"), owner=_msgbus_owner, args=(), notify=_on_settings_changed)


@persistent
def _on_load_pre(*_args) -> None:
    try:
        reset()
    except Exception as exc:
        log.error("LPV auto-update: reset on file load failed", exc_info=exc)


@persistent
def _on_load_post(*_args) -> None:
    try:
        _subscribe_settings()  # a file load clears message-bus subscriptions
    except Exception as exc:
        log.error("LPV auto-update: could not subscribe to the settings", exc_info=exc)


_HANDLERS = (
    ("depsgraph_update_post", _on_depsgraph_update),
    ("load_pre", _on_load_pre),
    ("load_post", _on_load_post),
)


def _remove_handlers() -> None:
    # Handlers are compared by identity; a reloaded module leaves its old functions behind, so
    # they are removed by module and name too.
    for list_name, function in _HANDLERS:
        handlers = getattr(bpy.app.handlers, list_name)
        for handler in list(handlers):
            if handler is function or (getattr(handler, "__module__", None) == __name__ and getattr(handler, "__name__", None) == function.__name__):
                handlers.remove(handler)


def register() -> None:
    _remove_handlers()
    for list_name, function in _HANDLERS:
        getattr(bpy.app.handlers, list_name).append(function)
    _subscribe_settings()


def unregister() -> None:
    _remove_handlers()
    bpy.msgbus.clear_by_owner(_msgbus_owner)
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    reset()

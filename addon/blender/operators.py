"""Bake LPV and Clear LPV.

Bake bakes the frames scene.lpv.frame_mode names (frames.frame_list) into one sequence. From the
UI it runs modally: frame after frame, the scene is read on the main thread, the engine works on
its own thread, and a timer moves Blender's progress bar (over all frames) and status text. Esc
cancels between frames, stages or propagation steps: the frame in progress is not written, and
frames already written are kept (each frame's write-back is transactional, so the sequence holds
whole frames only, and the node group lists exactly those): an hour of a long bake is not thrown
away by a late Esc, a second Bake goes on from there (kept frames are up to date), and the
operator still ends with an undo step, so Ctrl+Z takes them out again. With one frame the file is
left as it was. From scripts and headless runs (`bpy.ops.lpv.bake()`, EXEC_DEFAULT) the same run goes
synchronously through frames.bake_frames."""

from __future__ import annotations

import logging
import threading

import bpy

from ..engine import BakeCancelled
from . import frames, pipeline, writeback

log = logging.getLogger(__name__)

STAGE_LABELS = {"rsm": "shadow map", "inject": "injection", "occlusion": "geometry volume", "propagate": "propagation",
                "surfaces": "surfaces", "gather": "rays", "bounces": "bounces"}


class LPV_OT_bake(bpy.types.Operator):
    """Bake sun bounce light into a light propagation volume and show it in materials and a Volume object"""

    bl_idname = "lpv.bake"
    bl_label = "Bake LPV"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not frames.baking()  # one bake at a time: the engine thread is shared

    def execute(self, context):
        scene = context.scene
        try:
            report = frames.bake_frames(scene, frames.frame_list(scene), progress=self._print_progress)
        except Exception as exc:  # every failure reaches the user as one line, the log has the rest
            return self._fail(exc)
        self.report({"INFO"}, _done_message(report))
        return {"FINISHED"}

    def invoke(self, context, event):
        scene = context.scene
        self._progress = ("frame", 0.0)
        self._cancel = threading.Event()

        def progress(label, fraction):
            self._progress = (label, fraction)

        try:
            self._run = frames.BakeRun(scene, frames.frame_list(scene), progress=progress, should_cancel=self._cancel.is_set)
            # The first step reads the scene (all frames' boxes, then the first frame) at once, so
            # a scene that cannot bake fails here, before any modal state exists.
            if self._run.step(wait=False):
                self.report({"INFO"}, _done_message(self._run.report))
                return {"FINISHED"}
        except Exception as exc:
            return self._fail(exc)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        self._status(context, "Baking LPV (Esc to cancel)")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC" and not self._cancel.is_set():
            self._cancel.set()
            self._status(context, "Cancelling LPV bake...")
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        label, fraction = self._progress
        context.window_manager.progress_update(int(100 * fraction))
        try:
            # One step per timer tick: a frame read and started, or a finished frame written.
            done = self._run.step(wait=False)
        except Exception as exc:
            self._end(context)
            return self._fail(exc)
        if not done:
            if not self._cancel.is_set():
                count = len(self._run.frames)
                where = f"{label} ({self._run.index + 1}/{count}), " if count > 1 else ""
                self._status(context, f"Baking LPV: {where}{100 * fraction:.0f}%, Esc to cancel")
            return {"RUNNING_MODAL"}
        self._end(context)
        self.report({"INFO"}, _done_message(self._run.report))
        return {"FINISHED"}

    def cancel(self, context):
        # Blender ends the modal operator (e.g. the file is closed): stop the engine too.
        self._cancel.set()
        self._run.abort()
        self._end(context)

    def _end(self, context) -> None:
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        self._status(context, None)

    @staticmethod
    def _status(context, text) -> None:
        if context.workspace is not None:
            context.workspace.status_text_set(text)

    @staticmethod
    def _print_progress(stage, fraction) -> None:
        if bpy.app.background:
            log.debug("LPV bake: %s %.0f%%", stage, 100 * fraction)

    def _fail(self, exc: BaseException):
        if isinstance(exc, BakeCancelled):
            run = getattr(self, "_run", None)
            written = sum(1 for e in run.entries if e["action"] != "kept") if run is not None else 0
            if written:
                # FINISHED, not CANCELLED: Blender then records an undo step, so Ctrl+Z takes the
                # kept frames out of the file again (their files stay on disk, as after Clear).
                self.report({"WARNING"}, f"LPV bake cancelled: the {written} frame(s) already written are kept "
                                         "(Ctrl+Z removes them), the rest is unchanged")
                return {"FINISHED"}
            else:
                self.report({"WARNING"}, "LPV bake cancelled: nothing was changed")
            return {"CANCELLED"}
        log.error("LPV bake failed", exc_info=exc)
        self.report({"ERROR"}, "LPV bake failed: " + pipeline.one_line(exc))
        return {"CANCELLED"}


def _done_message(report: dict) -> str:
    totals = report.get("totals", {})
    if totals and not totals.get("baked") and not totals.get("reused") and not totals.get("empty"):
        return f"LPV is up to date, nothing baked ({report.get('summary', '')})"
    line = "Baked LPV: " + pipeline.summary_line(report)
    if len(report.get("frames_requested", [])) > 1:
        line = f"Baked LPV, {report['summary']}; {pipeline.summary_line(report)}"
    return line


class LPV_OT_clear(bpy.types.Operator):
    """Remove the baked light: the node group, images, material inserts and the LPV Volume object"""

    bl_idname = "lpv.clear"
    bl_label = "Clear LPV"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not frames.baking()

    def execute(self, context):
        try:
            writeback.clear(context.scene)
        except Exception as exc:
            log.error("Clear LPV failed", exc_info=exc)
            self.report({"ERROR"}, "Clear LPV failed: " + pipeline.one_line(exc))
            return {"CANCELLED"}
        context.scene.lpv.last_report = ""
        frames.forget(context.scene)
        self.report({"INFO"}, "LPV cleared (baked files stay on disk)")
        return {"FINISHED"}


# What the Auto preset sets: the planner's settings (engine.settings.PLANNED) in scene.lpv's terms.
# Explicit bounds (Object, Manual) are the artist's and stay; Scene bounds become Lit Surfaces.
def planned_properties() -> dict:
    from ..engine.settings import PLANNED, Settings

    values = {"use_cell_size": False, "converge": PLANNED.get("converge_fraction", 0.0) > 0.0,
              "bounce_threshold": Settings.bounce_threshold}  # the dataclass default
    return {**values, **scene_properties(PLANNED)}


def scene_properties(settings: dict) -> dict:
    """scene.lpv's values for an engine settings dict (PLANNED, a preset), whatever keys it has:
    an 'auto' value switches the field's Auto toggle on, a number switches it off and sets the
    field; `occlusion` is the enum's item, `converge_fraction` also sets Converge (on above 0),
    `probe_budget` None is 0 (off); keys that are a scene.lpv field of the same name are set as
    they are; others (`bounds_rule`: the bounds mode is the artist's) are left out."""
    from ..engine.settings import AUTO
    from .properties import LPV_SceneSettings

    values = {}
    toggles = {"rsm_size": "rsm_size_auto", "bounces": "bounces_auto", "cascades": "cascades_auto", "rays": "rays_auto"}
    fields = set(LPV_SceneSettings.__annotations__)
    for key, value in settings.items():
        if key in toggles:
            values[toggles[key]] = value == AUTO
            if value != AUTO:
                values[key] = int(value)
        elif key == "occlusion":
            values[key] = {AUTO: "AUTO", True: "ON", False: "OFF"}[value]
        elif key == "converge_fraction":
            values["converge"] = float(value) > 0.0
            values[key] = float(value) or 0.01
        elif key == "probe_budget":
            values[key] = int(value) if value is not None else 0
        elif key in fields:
            values[key] = value
    return values


class LPV_OT_apply_preset(bpy.types.Operator):
    """Set the bake to a measured quality preset (fixed resolution, iterations and shadow map size), or back to Auto (the planner
    decides from the scene)"""

    bl_idname = "lpv.apply_preset"
    bl_label = "LPV Quality Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: bpy.props.EnumProperty(
        name="Preset",
        items=[
            ("auto", "Auto", "The planner's settings: shadow map size, occlusion and bounces decided from the scene, "
                             "propagation until converged"),
            ("preview", "Preview", "Fastest: for blocking out light"),
            ("balanced", "Balanced", "The measured error of Final at a fraction of its time on most scenes"),
            ("final", "Final", "The lowest measured error against Cycles on the sample scenes"),
        ],
        default="balanced",
    )

    def execute(self, context):
        from ..engine.settings import PRESETS

        settings = context.scene.lpv
        if self.preset == "auto":
            values = planned_properties()
            if settings.bounds_mode == "SCENE":
                values["bounds_mode"] = "LIT"
        else:
            # A preset is a fixed bake, the one the accuracy tool measured: its numbers are what
            # runs (no automatic shadow map size, every iteration propagated, the geometry volume
            # built, the bounces its light calls for: settings.PRESETS).
            values = {"use_cell_size": False, "rsm_size_auto": False, "converge": False, "occlusion": "ON",
                      "cascades_auto": False, "cascades": 1, **scene_properties(PRESETS[self.preset])}
        for name, value in values.items():
            setattr(settings, name, value)
        self.report({"INFO"}, f"LPV preset {self.preset}: " + ", ".join(f"{k} {v}" for k, v in values.items()))
        return {"FINISHED"}


CLASSES = (LPV_OT_bake, LPV_OT_clear, LPV_OT_apply_preset)

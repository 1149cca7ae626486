"""Bake LPV and Clear LPV.

From the UI, Bake runs modally: the scene is read at once, the engine works on its own thread,
and a timer moves Blender's progress bar and status text; Esc cancels between stages or
propagation steps and leaves the file untouched. From scripts and headless runs
(`bpy.ops.lpv.bake()`, EXEC_DEFAULT) the same pipeline runs synchronously."""

from __future__ import annotations

import logging
import threading

import bpy

from ..engine import BakeCancelled, SceneError
from . import pipeline, writeback

log = logging.getLogger(__name__)

STAGE_LABELS = {"rsm": "shadow map", "inject": "injection", "geometry": "geometry volume", "propagate": "propagation"}


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, (SceneError, ValueError)):
        return text
    return f"{type(exc).__name__}: {text}"


class LPV_OT_bake(bpy.types.Operator):
    """Bake sun bounce light into a light propagation volume and show it in materials and a Volume object"""

    bl_idname = "lpv.bake"
    bl_label = "Bake LPV"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not LPV_OT_bake._running

    _running = False  # one bake at a time (the engine thread is shared)

    def execute(self, context):
        scene = context.scene
        try:
            volume = pipeline.bake_scene(scene, context.evaluated_depsgraph_get(), progress=self._print_progress)
        except Exception as exc:  # every failure reaches the user as one line, the log has the rest
            return self._fail(exc)
        self.report({"INFO"}, "Baked LPV: " + pipeline.summary_line(volume.stats))
        return {"FINISHED"}

    def invoke(self, context, event):
        scene = context.scene
        try:
            self._job = pipeline.prepare(scene, context.evaluated_depsgraph_get())
        except Exception as exc:
            return self._fail(exc)
        self._progress = ("rsm", 0.0)
        self._cancel = threading.Event()

        def progress(stage, fraction):
            self._progress = (stage, fraction)

        self._future = pipeline.run_engine(self._job, progress, self._cancel.is_set)
        LPV_OT_bake._running = True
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
        stage, fraction = self._progress
        context.window_manager.progress_update(int(100 * fraction))
        if not self._future.done():
            if not self._cancel.is_set():
                self._status(context, f"Baking LPV: {STAGE_LABELS.get(stage, stage)} ({100 * fraction:.0f}%), Esc to cancel")
            return {"RUNNING_MODAL"}
        self._end(context)
        try:
            volume = self._future.result()
            pipeline.finish(context.scene, self._job, volume)
        except BakeCancelled:
            self.report({"WARNING"}, "LPV bake cancelled: nothing was changed")
            return {"CANCELLED"}
        except Exception as exc:
            return self._fail(exc)
        self.report({"INFO"}, "Baked LPV: " + pipeline.summary_line(volume.stats))
        return {"FINISHED"}

    def cancel(self, context):
        # Blender ends the modal operator (e.g. the file is closed): stop the engine too.
        self._cancel.set()
        self._end(context)

    def _end(self, context) -> None:
        LPV_OT_bake._running = False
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
            self.report({"WARNING"}, "LPV bake cancelled: nothing was changed")
            return {"CANCELLED"}
        log.error("LPV bake failed", exc_info=exc)
        self.report({"ERROR"}, "LPV bake failed: " + _one_line(exc))
        return {"CANCELLED"}


class LPV_OT_clear(bpy.types.Operator):
    """Remove the baked light: the node group, images, material inserts and the LPV Volume object"""

    bl_idname = "lpv.clear"
    bl_label = "Clear LPV"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not LPV_OT_bake._running

    def execute(self, context):
        try:
            writeback.clear(context.scene)
        except Exception as exc:
            log.error("Clear LPV failed", exc_info=exc)
            self.report({"ERROR"}, "Clear LPV failed: " + _one_line(exc))
            return {"CANCELLED"}
        context.scene.lpv.last_report = ""
        self.report({"INFO"}, "LPV cleared (baked files stay on disk)")
        return {"FINISHED"}


CLASSES = (LPV_OT_bake, LPV_OT_clear)

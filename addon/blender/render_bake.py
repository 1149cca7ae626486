"""Bake on render: a render_pre handler that bakes a missing or stale frame before it renders.

Bake on render. A render_pre handler: Blender calls render_pre for a still (F12, -f) and for every
frame of an animation (Ctrl F12, -a), after it has set scene.frame_current to the frame and before
it builds the render's depsgraph, so what the handler writes is what the frame renders (checked
with the bpy module: bpy.ops.render.render(write_still=True) and animation=True). frame_change_pre
is not used: the render calls it after render_pre while it evaluates that frame, too late to add
datablocks safely and needless since render_pre already runs per frame. From the UI Blender runs
render_pre on the render job's thread: there the handler bakes only with Render > Lock Interface
on (the usual rule for handlers that change data during renders) and otherwise logs a warning.
"""

from __future__ import annotations

import logging
import threading
import time

import bpy
from bpy.app.handlers import persistent

from ..engine.scene import SceneError
from . import frames

log = logging.getLogger(__name__)


def is_up_to_date(scene, frame: int, force_frame_set: bool = False) -> bool:
    """Whether `frame` is in the baked sequence with its files on disk and the key of the scene as
    it is now at that frame. Moves the scene to `frame` to read it, then back."""
    run = frames.BakeRun(scene, [frame])
    run.force_frame_set = force_frame_set
    run.black_when_nothing = True  # as ensure_frame bakes it
    try:
        run._resolve_bounds()
        try:
            job = run._prepare_frame(frame)
        except SceneError as exc:
            grid = run._known_grid() if frames.no_light(exc) else None
            if grid is None:
                raise
            return run._is_current(frame, frames._no_light_key(str(exc), grid))
        return run._is_current(frame, frames.frame_key(job))
    finally:
        run._restore_frame()


def ensure_frame(scene, frame: int, force_frame_set: bool = False) -> bool:
    """Bake `frame` if its bake is missing or stale (reusing a frame with the same key where there
    is one); returns whether it baked or wrote anything (False: it was up to date)."""
    run = frames.BakeRun(scene, [frame])
    run.force_frame_set = force_frame_set
    run.black_when_nothing = True  # the render must not show the last frame's light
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

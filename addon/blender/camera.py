"""The active camera as the engine needs it: its view frustum as focus planes (Limit to Camera)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..engine.scene import SceneError
from . import extract


def camera_focus_planes(scene, depsgraph=None) -> Optional[tuple]:
    """The active camera's view frustum as Settings.focus_planes: half-spaces (a, b, c, d), inside
    where a x + b y + c z + d >= 0. Left, right, top and bottom pass through the camera position
    and the edges of camera.view_frame (its frame at the scene's render aspect and shift; for an
    orthographic camera they are parallel to the view direction), near and far are the clip
    distances. The camera is read evaluated (animation, constraints) from `depsgraph`, or else from
    the scene's own. A panoramic camera sees all around: None (no limit). Raises SceneError
    without a camera."""
    camera = scene.camera
    if camera is None or camera.type != "CAMERA":
        raise SceneError("Limit to Camera is on but the scene has no active camera: set Scene > Camera, or turn the limit off")
    camera = camera.evaluated_get(depsgraph if depsgraph is not None else extract.evaluated_depsgraph(scene))
    data = camera.data
    if data.type == "PANO":
        return None
    matrix = camera.matrix_world.normalized()  # the view ignores the object's scale
    apex = np.asarray(matrix.translation, dtype=np.float64)
    rotation = np.asarray(matrix.to_3x3(), dtype=np.float64)
    forward = rotation @ np.array([0.0, 0.0, -1.0])
    forward /= np.linalg.norm(forward)
    corners = [np.asarray(matrix @ corner, dtype=np.float64) for corner in data.view_frame(scene=scene)]
    inside = np.mean(corners, axis=0)  # the frame's centre: inside every side plane
    planes = []
    for a, b in zip(corners, corners[1:] + corners[:1]):
        if data.type == "ORTHO":
            normal = np.cross(b - a, forward)
        else:
            normal = np.cross(a - apex, b - apex)
        length = np.linalg.norm(normal)
        if length < 1e-12:
            continue
        normal /= length
        d = -float(normal @ a)
        if normal @ inside + d < 0.0:
            normal, d = -normal, -d
        planes.append((*normal, d))
    planes.append((*forward, -float(forward @ apex) - float(data.clip_start)))
    planes.append((*(-forward), float(forward @ apex) + float(data.clip_end)))
    return tuple(tuple(float(v) for v in plane) for plane in planes)

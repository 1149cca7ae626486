"""What the command-line tests share (test_cli.py, test_farm.py): running `python -m addon`, the
small bake settings, and temp copies of a sample with a keyframed sun."""

from __future__ import annotations

import math
import subprocess
import sys

import bpy

from lpv_testing import ROOT

SAMPLE = ROOT / "sample_scenes" / "cornell_open.blend"
SMALL = ["--resolution", "8", "--iterations", "4", "--rsm-size", "64", "--backend", "cpu", "--probe-budget", "500", "--rays", "32"]


def cli(*args, timeout=120, env=None):
    return subprocess.run([sys.executable, "-m", "addon", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


def animated_sample(folder, frames: int = 6) -> dict:
    """Temp copies of the sample: "animated", its sun keyframed over frames 1..frames (a new
    direction every frame), and "no_sun", the same without the sun."""
    bpy.ops.wm.open_mainfile(filepath=str(SAMPLE))
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, frames
    sun = next(o for o in bpy.data.objects if o.type == "LIGHT" and o.data.type == "SUN")
    sun.rotation_mode = "XYZ"  # the sample keeps a quaternion
    base = tuple(sun.rotation_euler)
    for frame in range(1, frames + 1):
        sun.rotation_euler = (base[0], base[1] + math.radians(4.0 * frame), base[2] + math.radians(15.0 * frame))
        sun.keyframe_insert("rotation_euler", frame=frame)
    animated = folder / "animated.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(animated), copy=True)
    bpy.data.objects.remove(sun)
    no_sun = folder / "no_sun.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(no_sun), copy=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return {"animated": animated, "no_sun": no_sun, "folder": folder}

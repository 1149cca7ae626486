"""What the command-line tests share (test_cli.py, test_farm.py): running `python -m addon`, the
small bake settings, and temp copies of a sample with a keyframed sun."""

from __future__ import annotations

import subprocess
import sys

import bpy

from lpv_testing import ROOT

SAMPLE = ROOT / "sample_scenes" / "cornell_open.blend"


def sample_path(folder):
    """The cornell_open sample: the committed .blend, saved by Blender 5.0, which 4.5 reads; 4.2
    cannot read a 5.0 file, so there it is built again from its source (tools.build_sample_blends,
    which made the committed one)."""
    if bpy.app.version >= (4, 5, 0):
        return SAMPLE
    from sample_scenes import procedural
    from tools.build_sample_blends import build_blend

    path = folder / "cornell_open_built.blend"
    if not path.exists():
        build_blend(procedural.load("cornell_open"), path)
    return path
SMALL = ["--resolution", "8", "--iterations", "4", "--rsm-size", "64", "--backend", "cpu", "--probe-budget", "500", "--rays", "32"]


def cli(*args, timeout=120, env=None):
    return subprocess.run([sys.executable, "-m", "addon", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


def animated_sample(folder, frames: int = 6) -> dict:
    """Temp copies of the sample: "animated", its sun keyframed over frames 1..frames (a new
    direction every frame), and "no_sun", the same without the sun."""
    from tools.bench.farm import turn_the_sun

    bpy.ops.wm.open_mainfile(filepath=str(sample_path(folder)))
    sun = turn_the_sun(frames, 4.0, 15.0)
    animated = folder / "animated.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(animated), copy=True)
    bpy.data.objects.remove(sun)
    no_sun = folder / "no_sun.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(no_sun), copy=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return {"animated": animated, "no_sun": no_sun, "folder": folder}

"""`python -m addon bake`: bakes a sub-range of a .blend's animation into a folder, one line per
frame, saves nothing unless asked; errors exit non-zero with one line on stderr."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import bpy
import pytest

from lpv_testing import ROOT

SAMPLE = ROOT / "sample_scenes" / "cornell_open.blend"
SMALL = ["--resolution", "8", "--iterations", "4", "--rsm-size", "64", "--backend", "cpu", "--probe-budget", "500", "--rays", "32"]


def cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "addon", *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def blends(tmp_path_factory):
    """Temp copies of the sample: one with a keyframed sun over frames 1-6, one with no sun."""
    folder = tmp_path_factory.mktemp("cli")
    bpy.ops.wm.open_mainfile(filepath=str(SAMPLE))
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 6
    sun = next(o for o in bpy.data.objects if o.type == "LIGHT" and o.data.type == "SUN")
    sun.rotation_mode = "XYZ"  # the sample keeps a quaternion
    base = tuple(sun.rotation_euler)
    for frame in range(1, 7):
        sun.rotation_euler = (base[0], base[1] + math.radians(4.0 * frame), base[2] + math.radians(15.0 * frame))
        sun.keyframe_insert("rotation_euler", frame=frame)
    animated = folder / "animated.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(animated), copy=True)
    bpy.data.objects.remove(sun)
    no_sun = folder / "no_sun.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(no_sun), copy=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return {"animated": animated, "no_sun": no_sun, "folder": folder}


def test_bakes_exactly_the_sub_range(blends, tmp_path):
    before = blends["animated"].read_bytes()
    out = tmp_path / "frames"
    result = cli("bake", blends["animated"], "--frames", "3-5", "--output", out, *SMALL)
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith("frame ")]
    assert len(lines) == 3 and all("baked in" in line for line in lines), result.stdout
    assert [line.split()[1] for line in lines] == ["3", "4", "5"]
    assert "3 frames: 3 baked, 0 reused" in result.stdout
    names = sorted(os.listdir(out))
    exr = sorted(n for n in names if n.endswith(".exr"))
    assert exr == sorted(f"lpv_{kind}_{f:04d}.exr" for kind in ("probes", "planes") for f in (3, 4, 5))  # the rays transport's
    vdb = sorted(n for n in names if n.endswith(".vdb"))
    assert [n[-8:-4] for n in vdb] == ["0003", "0004", "0005"]
    assert blends["animated"].read_bytes() == before  # nothing saved by default
    assert not (blends["animated"].parent / "lpv").exists()


def test_save_keeps_the_bake_in_the_file(blends, tmp_path, blender):  # `blender`: scene.lpv registered here
    path = tmp_path / "saved.blend"
    path.write_bytes(blends["animated"].read_bytes())
    result = cli("bake", path, "--frames", "2", "--save", *SMALL)  # default output: //lpv/
    assert result.returncode == 0, result.stderr
    assert sorted(n for n in os.listdir(tmp_path / "lpv") if n.endswith(".exr")) == ["lpv_planes_0002.exr", "lpv_probes_0002.exr"]
    bpy.ops.wm.open_mainfile(filepath=str(path))
    try:
        assert [int(f) for f in bpy.data.node_groups["LPV Indirect"]["lpv_frames"]] == [2]
        report = json.loads(bpy.context.scene.lpv.last_report)  # the rays settings from the command line
        assert (report["transport"], report["rays_per_probe"]) == ("rays", 32) and 0 < report["probes"] < 2000
    finally:
        bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file"),
    ("no_sun", "sun"),
    ("backwards", "ends before it starts"),
    ("malformed", "expected a-b"),
    ("bad_rays", "rays must be"),
])
def test_errors_exit_non_zero_with_one_line(blends, tmp_path, case, message):
    args = {
        "missing": ("bake", tmp_path / "nope.blend", "--frames", "1-2"),
        "no_sun": ("bake", blends["no_sun"], "--frames", "1", "--output", tmp_path, *SMALL),
        "backwards": ("bake", blends["animated"], "--frames", "5-3"),
        "malformed": ("bake", blends["animated"], "--frames", "a-b"),
        "bad_rays": ("bake", blends["animated"], "--frames", "1", "--rays", "0"),
    }[case]
    result = cli(*args)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0].lower(), result.stderr

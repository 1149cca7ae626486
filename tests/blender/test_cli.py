"""`python -m addon bake`: bakes a sub-range of a .blend's animation into a folder, one line per
frame, saves nothing unless asked; errors exit non-zero with one line on stderr."""

from __future__ import annotations

import json
import os

import bpy
import pytest
from cli_testing import SMALL, animated_sample, cli, sample_path

from blender_testing import EXIT_BEFORE_BLENDER_EXIT


@pytest.fixture(scope="module")
def blends(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    blends = animated_sample(folder)
    bpy.ops.wm.open_mainfile(filepath=str(sample_path(folder)))  # the sample as it is: nothing moves
    bpy.context.scene.frame_start, bpy.context.scene.frame_end = 1, 3
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "no_anim.blend"), copy=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return {**blends, "no_anim": folder / "no_anim.blend"}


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
    ("read_only_output", "cannot write to the output folder"),
    ("too_many_frames", "--max-frames"),
    ("not_a_blend", "blender cannot open it"),
    ("plan_and_settings", "the settings come from the plan"),
])
def test_errors_exit_non_zero_with_one_line(blends, tmp_path, case, message):
    args = {
        "missing": ("bake", tmp_path / "nope.blend", "--frames", "1-2"),
        "no_sun": ("bake", blends["no_sun"], "--frames", "1", "--output", tmp_path, *SMALL),
        "backwards": ("bake", blends["animated"], "--frames", "5-3"),
        "malformed": ("bake", blends["animated"], "--frames", "a-b"),
        "bad_rays": ("bake", blends["animated"], "--frames", "1", "--rays", "0"),
        "read_only_output": ("bake", blends["animated"], "--output", "/proc/nope", *SMALL),
        "too_many_frames": ("bake", blends["animated"], "--frames", "0-1000000"),
        "not_a_blend": ("bake", garbage_blend(tmp_path)),
        "plan_and_settings": ("bake", blends["animated"], "--plan", plan_file(tmp_path), "--rays", "8"),
    }[case]
    result = cli(*args)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0].lower(), result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    if case in ("read_only_output", "too_many_frames"):
        assert "frame " not in result.stdout  # refused before any work


def garbage_blend(folder):
    path = folder / "garbage.blend"
    path.write_bytes(bytes(range(256)) * 8)
    return path


def plan_file(folder):
    path = folder / "plan.json"
    path.write_text(json.dumps({"format": 1, "scene": "Scene", "frames": [1, 1], "overrides": {}, "sequence": None}))
    return path


def test_usage_without_a_command():
    result = cli()
    assert result.returncode == 2
    assert "usage: python -m addon" in result.stderr and "--workers 2" in result.stderr  # with an example
    help_text = cli("bake", "--help").stdout
    assert "default: the current frame only" in help_text and "--max-frames" in help_text


def test_current_frame_by_default_then_up_to_date_and_reused_frames_linked(blends, tmp_path):
    out = tmp_path / "frames"
    result = cli("bake", blends["animated"], "--output", out, *SMALL)  # no --frames: the current frame (1)
    assert result.returncode == 0, result.stderr
    assert [line for line in result.stdout.splitlines() if line.startswith("frame ")] == [
        next(line for line in result.stdout.splitlines() if line.startswith("frame 1 (1/1): baked in"))]

    # A static scene: frames 2-3 are frame 1's volume, stored once (hard links), and say so.
    static = tmp_path / "static"
    result = cli("bake", blends["no_anim"], "--frames", "1-3", "--output", static, *SMALL)
    assert result.returncode == 0, result.stderr
    assert "3 frames: 1 baked, 2 reused" in result.stdout
    assert "frame 2 (2/3): reused frame 1" in result.stdout
    for name in ("lpv_probes_{:04d}.exr", "lpv_planes_{:04d}.exr"):
        assert os.path.samefile(static / name.format(1), static / name.format(3))
    vdbs = sorted(static.glob("lpv_volume_g*_000[13].vdb"))
    assert len(vdbs) == 2 and os.path.samefile(*vdbs)
    assert json.loads((static / "lpv_levels_0003.json").read_text())["same_as"] == 1

    # A re-run (nothing saved in the .blend) finds every frame's files current by their key...
    again = cli("bake", blends["no_anim"], "--frames", "1-3", "--output", static, *SMALL)
    assert again.returncode == 0, again.stderr
    assert "3 frames: 0 baked, 0 reused, 3 already up to date" in again.stdout
    # ... and other settings are other keys: baked again.
    other = cli("bake", blends["no_anim"], "--frames", "1", "--output", static, *SMALL[:-1], "16")
    assert "1 frame: 1 baked" in other.stdout, other.stdout + other.stderr


def test_every_panel_setting_is_accepted(blends, tmp_path):
    from addon import cli as command_line

    args = command_line._parser().parse_args([
        "bake", "x.blend", "--reemission", "directional", "--transport", "lpv", "--occlusion", "auto", "--bounces", "auto",
        "--bounce-threshold", "0.05", "--cascades", "auto", "--cell-size", "0.25", "--rsm-size", "auto", "--rays", "auto",
        "--converge-fraction", "0.01", "--bounds-rule", "all", "--memory-budget-gb", "2", "--backend", "cpu"])
    overrides = command_line.settings_overrides(args)
    assert overrides == {"reemission": "directional", "transport": "lpv", "occlusion": "auto", "bounces": "auto",
                         "bounce_threshold": 0.05, "cascades": "auto", "cell_size": 0.25, "rsm_size": "auto", "rays": "auto",
                         "converge_fraction": 0.01, "bounds_rule": "all", "memory_budget_bytes": 2_000_000_000, "backend": "cpu"}
    result = cli("bake", blends["animated"], "--frames", "2", "--output", tmp_path, "--transport", "lpv",
                 "--reemission", "directional", "--resolution", "8", "--iterations", "4", "--rsm-size", "64", "--backend", "cpu")
    assert result.returncode == 0, result.stderr
    assert "1 frame: 1 baked" in result.stdout


def test_the_readme_python_snippet_runs_as_pasted(tmp_path):
    """The README's scripting example, in a fresh bpy process that has only opened a .blend (no
    add-on registered): the API registers what it needs."""
    from lpv_testing import ROOT

    readme = (ROOT / "README.md").read_text()
    snippet = readme.split("```python\n", 1)[1].split("```", 1)[0]
    blend = tmp_path / "scripted.blend"
    blend.write_bytes(sample_path(tmp_path).read_bytes())
    prelude = f"import bpy\nbpy.ops.wm.open_mainfile(filepath={str(blend)!r})\n"
    check = "\nassert vol.irradiance([[0.0, 0.0, 0.5]], [[0.0, 0.0, 1.0]]).shape == (1, 3)\nprint('snippet ok', vol.grid.dims)\n"
    check += EXIT_BEFORE_BLENDER_EXIT  # the bpy modules of 4.2/4.5 crash in their exit handlers (README, Limits)
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", prelude + snippet + check], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "snippet ok" in result.stdout
    assert (tmp_path / "lpv").is_dir()  # the scene's Output Folder, next to the .blend

"""The accuracy tool against Blender: the Cycles reference's units and noise estimate, its cache,
and the quick sweep end to end (what CI runs so the tool cannot rot)."""

from __future__ import annotations

import csv
import math
import subprocess
import sys

import bpy
import numpy as np
import pytest

from blender_testing import sample_blend
from lpv_testing import ROOT
from tools.accuracy import reference

SAMPLE = ROOT / "sample_scenes" / "cornell_open.blend"


def open_sample():
    bpy.ops.wm.open_mainfile(filepath=str(sample_blend(SAMPLE)))
    return bpy.context.scene


def test_reference_direct_pass_is_the_sun_irradiance_over_pi():
    """pi x DiffDir on a sunlit surface is S max(0, -d.n): the units of docs/physics.md, and the
    reference's Position/Normal really are the points its passes describe."""
    scene = open_sample()
    sun = next(o for o in scene.objects if o.type == "LIGHT" and o.data.type == "SUN")
    travel = -np.array(sun.matrix_world.to_3x3().col[2])  # a sun shines along its local -Z
    ref = reference.render_reference(scene, 32, 24, 8)
    expected = sun.data.energy * np.clip(-(ref.normal @ travel), 0.0, None)
    lit = ref.surface & (expected > 0.1 * sun.data.energy) & (ref.direct_irradiance[..., 1] > 0.5 * expected)  # not in shadow
    assert lit.sum() > 50
    got = ref.direct_irradiance[lit] / expected[lit][:, None]
    assert np.median(got) == pytest.approx(1.0, abs=0.01)
    assert np.all(np.isfinite(ref.indirect_irradiance)) and ref.indirect_irradiance[ref.surface].mean() > 0
    world = np.linalg.norm(ref.normal, axis=-1) == 0.0
    assert world.sum() > 0 and np.all(ref.indirect_irradiance[world] == 0.0)  # the world is black
    assert (~ref.surface & ~world).sum() < 0.05 * ref.surface.size  # silhouette pixels left out are few


def test_reference_noise_estimate_falls_as_one_over_root_samples():
    scene = open_sample()
    noise = {}
    for samples in (4, 64):
        ref = reference.render_reference(scene, 32, 24, samples)
        e = ref.indirect_irradiance[ref.surface]
        noise[samples] = math.sqrt(np.mean(ref.indirect_noise_irradiance[ref.surface] ** 2) / np.mean(e**2))
    assert 2.5 < noise[4] / noise[64] < 6.5  # sqrt(16) = 4, itself estimated from a few hundred pixels


def test_reference_cache_is_keyed_by_file_and_settings(tmp_path):
    open_sample()
    lines = []
    first = reference.cached_reference(SAMPLE, 16, 12, 4, tmp_path, log=lines.append)
    again = reference.cached_reference(SAMPLE, 16, 12, 4, tmp_path, log=lines.append)
    assert "rendering" in lines[0] and "from the cache" in lines[1]
    assert np.array_equal(first.diffuse_indirect, again.diffuse_indirect) and first.key == again.key
    assert reference.reference_key(SAMPLE, 16, 12, 8) != first.key
    assert reference.reference_key(ROOT / "sample_scenes" / "courtyard.blend", 16, 12, 4) != first.key
    assert len(list(tmp_path.glob("*.npz"))) == 1  # no partial file left


def test_quick_sweep_writes_its_reports(tmp_path):
    sample_blend(SAMPLE)  # the sweep opens every sample .blend
    done = subprocess.run([sys.executable, "-m", "tools.accuracy", "--quick", "--output", str(tmp_path / "out"),
                           "--cache", str(tmp_path / "cache")], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    out = tmp_path / "out"
    for name in ("accuracy.csv", "accuracy.md", "accuracy.png", "rows.json",
                 "cornell_open_strip.png", "window_room_strip.png", "courtyard_strip.png"):
        assert (out / name).stat().st_size > 0, name
    with open(out / "accuracy.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {r["scene"] for r in rows} == {"cornell_open", "window_room", "courtyard"}
    for scene in ("cornell_open", "window_room", "courtyard"):
        bakes = [r for r in rows if r["scene"] == scene and r["method"] == "lpv"]
        rays = [r for r in bakes if r["family"].startswith("rays")]
        lpv = [r for r in bakes if not r["family"].startswith("rays")]
        cycles = [r for r in rows if r["scene"] == scene and r["method"] == "cycles"]
        assert len(rays) == 1 and len(lpv) == 3 and len(cycles) == 2
        for r in bakes + cycles:
            assert math.isfinite(float(r["rrmse"])) and float(r["image_rrmse_no_indirect"]) > 0
        # Two backends, one result: the numpy row measures the same error as the GPU row.
        gpu = next(r for r in lpv if r["family"] == "resolution x iterations")
        cpu = next(r for r in lpv if r["family"] == "numpy backend")
        assert float(cpu["rrmse"]) == pytest.approx(float(gpu["rrmse"]), rel=1e-3)
        # More samples, less Cycles error.
        assert float(cycles[1]["rrmse"]) < float(cycles[0]["rrmse"])
    merged = tmp_path / "merged"
    again = subprocess.run([sys.executable, "-m", "tools.accuracy", "--merge", str(out / "rows.json"), "--output", str(merged)],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (merged / "accuracy.md").read_text().split("\n", 1)[1] == (out / "accuracy.md").read_text().split("\n", 1)[1]


def test_unknown_scene_fails_with_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "tools.accuracy", "--quick", "--scenes", "nowhere", "--output", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == ["accuracy failed: ValueError: no sample scene named nowhere"]


def test_quick_planner_check_records_rows_times_and_decisions(tmp_path):
    """`--planner --quick` on one scene: the Final, planner and diagnosis rows are written with
    positive bake times and the planner's decisions (times and the 1-point target are not checked:
    they are what the full run measures, docs/accuracy/planner.md)."""
    sample_blend(SAMPLE)
    import json

    done = subprocess.run([sys.executable, "-m", "tools.accuracy", "--planner", "--quick", "--scenes", "cornell_open",
                           "--output", str(tmp_path / "out"), "--cache", str(tmp_path / "cache")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| cornell_open |" in done.stdout  # the summary table is printed
    assert (tmp_path / "out" / "planner.md").read_text().count("| cornell_open |") >= 2
    data = json.loads((tmp_path / "out" / "planner.json").read_text())
    rows = {r["settings"]["key"]: r for r in data["rows"]}
    for key in ("final", "planner", "planner_own_bounds", "planner_bounces_auto", "planner_occlusion_on",
                "planner_rsm_final", "planner_all_steps"):
        row = rows[key]
        assert row["scene"] == "cornell_open" and row["seconds"] > 0 and all(t > 0 for t in row["settings"]["seconds_runs"])
        assert math.isfinite(row["metrics"]["rrmse"]) and row["settings"]["iterations"] > 0
    decisions = {d["decision"]: d for d in rows["planner"]["settings"]["plan"]}
    for name in ("rsm_size", "occlusion", "iterations", "iterations_run"):
        assert decisions[name]["automatic"] and decisions[name]["reason"], name
    assert rows["planner"]["settings"]["requested"]["bounces"] == 1 and rows["planner"]["settings"]["bounces"] == 1
    assert {d["decision"]: d for d in rows["planner_own_bounds"]["settings"]["plan"]}["bounds"]["automatic"]
    assert {d["decision"]: d for d in rows["planner_bounces_auto"]["settings"]["plan"]}["bounces"]["automatic"]
    assert rows["final"]["settings"]["rsm_size"] == 1024 and rows["final"]["settings"]["iterations"] == 32
    summary = data["summary"][0]
    assert summary["scene"] == "cornell_open" and summary["time_ratio"] > 0 and math.isfinite(summary["diff_pp"])

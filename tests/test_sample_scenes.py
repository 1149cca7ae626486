"""The sample scenes and the main job: every scene builds, bakes and renders; the job's contract
(files written, one-line error and non-zero exit on failure) holds."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from addon.engine import Settings, bake
from lpv_testing import ROOT
from sample_scenes import procedural
from tools import raycast


@pytest.mark.parametrize("name", sorted(procedural.SCENES))
def test_scene_bakes_and_bounce_light_only_adds(name):
    sample = procedural.load(name)
    lo, hi = (np.array(b) for b in sample.bounds)
    assert np.all(hi > lo)
    vol = bake(sample.scene, Settings(resolution=12, bounds=sample.bounds, iterations=8, rsm_size=128, backend="cpu"))
    assert np.all(np.array(vol.stats["flux"]["injected"]) > 0)
    camera = dataclasses.replace(sample.camera, width=48, height=36)
    hits = raycast.trace_camera(sample.scene, camera)
    assert hits.hit.mean() > 0.5  # the camera looks at the scene
    direct = raycast.direct_irradiance(sample.scene, hits)
    indirect = np.zeros_like(direct)
    indirect[hits.hit] = vol.irradiance(hits.position[hits.hit], hits.normal[hits.hit])
    assert np.all(np.isfinite(indirect)) and indirect.min() >= 0.0 and indirect.max() > 0.0
    # Somewhere in the image the sun does not reach but bounce light does.
    shadowed = hits.hit & (raycast.luminance(direct) == 0.0)
    assert (raycast.luminance(indirect)[shadowed] > 0.0).any()


def run_main_job(*args):
    job = [sys.executable, "-m", "tools.main_job", "--scene", "cornell_open", "--backend", "cpu", *args]
    return subprocess.run(job, cwd=ROOT, capture_output=True, text=True, timeout=900)


@pytest.mark.parametrize("renderer", ["raycast", "cycles"])
def test_main_job_writes_its_files(tmp_path, renderer):
    done = run_main_job("--renderer", renderer, "--output", str(tmp_path))
    assert done.returncode == 0, done.stderr
    suffixes = ("_before.png", "_after.png", ".npz") + (("_indirect.png",) if renderer == "raycast" else ())
    for suffix in suffixes:
        assert (tmp_path / f"cornell_open{suffix}").stat().st_size > 0
    assert f"cornell_open: renderer={renderer} backend=cpu" in done.stdout
    if renderer == "cycles":  # the renders read the files the bake wrote
        assert list((tmp_path / "cornell_open_lpv").glob("*.exr"))


def test_main_job_fails_with_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    failed = run_main_job("--renderer", "raycast", "--output", str(blocker))
    assert failed.returncode != 0
    assert len(failed.stderr.strip().splitlines()) == 1 and "main_job failed" in failed.stderr

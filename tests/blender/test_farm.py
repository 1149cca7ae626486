"""Farm bakes on Dask (addon/farm.py): a local cluster of two worker processes gives the files of
the single-process bake bit for bit; a worker process that dies has its chunk retried on another
and the run completes; a .blend the workers cannot open gives one clear error."""

from __future__ import annotations

import os
import re

import bpy
import pytest
from cli_testing import SMALL, animated_sample, cli

FRAMES = "1-6"


@pytest.fixture(scope="module")
def blends(tmp_path_factory):
    return animated_sample(tmp_path_factory.mktemp("farm"), frames=6)


@pytest.fixture(scope="module")
def single(blends, tmp_path_factory):
    out = tmp_path_factory.mktemp("single")
    result = cli("bake", blends["animated"], "--frames", FRAMES, "--output", out, *SMALL, timeout=300)
    assert result.returncode == 0, result.stderr
    return out


VDB = re.compile(r"lpv_volume_g\d+_(\d{4})\.vdb")


def light_files(folder) -> dict[str, bytes]:
    """The frames' files by name (an OpenVDB file by its frame: its generation is per process),
    the OpenVDB header's random uuid blanked (bytes 21-56 of the file: the format's own id)."""
    files = {}
    for name in sorted(os.listdir(folder)):
        data = (folder / name).read_bytes() if (folder / name).is_file() else None
        if name.endswith(".exr") or re.fullmatch(r"lpv_levels_\d{4}\.json", name):
            files[name] = data
        elif match := VDB.fullmatch(name):
            files[f"volume_{match.group(1)}"] = data[:21] + b"-" * 36 + data[57:]
    return files


def test_two_local_workers_give_the_single_process_files(blends, single, tmp_path):
    out = tmp_path / "farm"
    result = cli("bake", blends["animated"], "--frames", FRAMES, "--output", out, "--workers", "2", "--chunk", "2", *SMALL,
                 timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "on a local cluster of 2 worker processes" in result.stdout
    assert [line.split()[1:3] for line in result.stdout.splitlines() if line.startswith("frame ")] and \
        sorted(int(line.split()[1]) for line in result.stdout.splitlines() if line.startswith("frame ")) == list(range(1, 7))
    assert re.search(r"farm: 6/6 frames, [\d.]+ frames/min", result.stdout)
    assert "6 frames baked on 2 workers" in result.stdout
    expected, got = light_files(single), light_files(out)
    assert sorted(got) == sorted(expected) and len(expected) == 6 * 4
    assert [name for name in expected if got[name] != expected[name]] == []

    # Idempotent: a re-run finds every frame current and bakes nothing; with --save the client
    # then puts the frames into the .blend (from the stage cache the workers filled).
    saved = tmp_path / "saved.blend"
    saved.write_bytes(blends["animated"].read_bytes())
    again = cli("bake", saved, "--frames", FRAMES, "--output", out, "--workers", "2", "--chunk", "3", "--save", *SMALL,
                timeout=600)
    assert again.returncode == 0, again.stderr
    farm_lines = again.stdout.split("putting the farm's frames into the .blend")[0].splitlines()
    assert sum("up to date" in line for line in farm_lines if line.startswith("frame ")) == 6
    assert "6 frames: 6 baked (6 from the stage cache)" in again.stdout
    assert [name for name, data in light_files(out).items() if name.startswith("lpv_probes") and data != expected[name]] == []
    bpy.ops.wm.open_mainfile(filepath=str(saved))
    try:
        assert [int(f) for f in bpy.data.node_groups["LPV Indirect"]["lpv_frames"]] == list(range(1, 7))
    finally:
        bpy.ops.wm.read_factory_settings(use_empty=True)


def test_a_killed_worker_has_its_frames_retried(blends, single, tmp_path):
    out, marker = tmp_path / "farm", tmp_path / "killed.txt"
    env = dict(os.environ, LPV_FARM_CRASH_ONCE=f"3:{marker}")
    result = cli("bake", blends["animated"], "--frames", FRAMES, "--output", out, "--workers", "2", "--chunk", "2", *SMALL,
                 timeout=600, env=env)
    assert marker.exists(), "the injected crash did not happen"
    assert result.returncode == 0, result.stdout + result.stderr
    assert "6 frames baked on 2 workers" in result.stdout
    expected, got = light_files(single), light_files(out)
    assert [name for name in expected if got.get(name) != expected[name]] == []


def test_a_running_scheduler_and_its_workers(blends, single, tmp_path):
    """--scheduler: a `dask scheduler` and a `dask worker` started as a farm starts them, from this
    environment but in another folder (tools/setup.sh puts the repository on its path)."""
    import socket
    import subprocess
    import sys
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    logs = tmp_path / "logs"
    logs.mkdir()
    started = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                 "--no-dashboard"], cwd=logs, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        time.sleep(2.0)
        started.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nworkers", "2", "--nthreads", "1",
                                         "--no-dashboard"], cwd=logs, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        out = tmp_path / "farm"
        result = cli("bake", blends["animated"], "--frames", "2-5", "--output", out, "--scheduler", address, *SMALL, timeout=600)
        assert result.returncode == 0, result.stdout + result.stderr
        assert f"on {address} (" in result.stdout and "4 frames baked on" in result.stdout
        expected, got = light_files(single), light_files(out)
        assert sorted(got) == sorted(n for n in expected if re.search(r"000[2-5]", n))
        assert [name for name in got if got[name] != expected[name]] == []
    finally:
        for process in reversed(started):
            process.terminate()
            process.wait(timeout=30)


def test_a_blend_the_workers_cannot_open_is_one_clear_error(blends, tmp_path):
    from addon import cli as command_line
    from addon import farm

    bad = tmp_path / "unreadable.blend"
    bad.write_bytes(b"BLENDER-v500" + bytes(4000))  # a header and nothing behind it
    plan = tmp_path / command_line.PLAN_FILE
    plan.write_text('{"format": 1, "scene": "Scene", "frames": [1, 4], "overrides": {}, "sequence": null}')
    lines = []

    class Out:
        def write(self, text):
            lines.append(text)

        def flush(self):
            pass

    result = farm.bake_on_cluster(str(bad), "Scene", [1, 2, 3, 4], str(tmp_path / "out"), str(plan), workers=2, chunk=2, out=Out())
    assert not result.ok
    assert result.summary.startswith("4 of 4 frames failed after retries (frames 1-2, 3-4; frames 1-2:")
    assert "cannot open" in result.summary and "\n" not in result.summary
    assert all(chunk.error and "Traceback" not in chunk.error for chunk in result.chunks)

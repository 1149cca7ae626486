"""Farm throughput: frames per minute of one moving-sun shot baked by the command line in one
process, and on local Dask clusters of 1, 2, ... worker processes, in one run (so the ratios
compare like with like on this machine). Needs bpy; prints numbers and asserts nothing.

    .venv/bin/python -m tools.bench.farm [--frames 12] [--workers 1,2] [--scene cornell_open] [--preset balanced]

The shot is a temp copy of a sample scene whose sun turns a little every frame (a new bake per
frame, nothing reused), baked at a quality preset's settings with `python -m addon bake`. Each
configuration bakes into a fresh folder; the time is the whole command's, Blender's start and the
planning included, since that is what a farm pays.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def turn_the_sun(frames: int, tilt_degrees: float, turn_degrees: float):
    """Keyframe the open file's sun over frames 1..frames: every frame it tilts and turns by these
    angles more (a new bake every frame). Returns the sun object."""
    import bpy

    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, frames
    sun = next(o for o in bpy.data.objects if o.type == "LIGHT" and o.data.type == "SUN")
    sun.rotation_mode = "XYZ"  # the samples keep a quaternion
    base = tuple(sun.rotation_euler)
    for frame in range(1, frames + 1):
        sun.rotation_euler = (base[0], base[1] + math.radians(tilt_degrees * frame), base[2] + math.radians(turn_degrees * frame))
        sun.keyframe_insert("rotation_euler", frame=frame)
    return sun


def make_shot(scene: str, frames: int, folder: Path) -> Path:
    import bpy

    bpy.ops.wm.open_mainfile(filepath=str(REPO_ROOT / "sample_scenes" / f"{scene}.blend"))
    turn_the_sun(frames, 1.5, 5.0)
    path = folder / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    return path


def preset_flags(preset: str) -> list[str]:
    """The command-line flags of a quality preset (engine.settings.PRESETS): every one is a flag."""
    from addon.engine.settings import PRESETS

    return [arg for name, value in PRESETS[preset].items() for arg in ("--" + name.replace("_", "-"), str(value))]


def bake(shot: Path, frames: int, output: Path, flags: list[str], workers=None) -> float:
    command = [sys.executable, "-m", "addon", "bake", str(shot), "--frames", f"1-{frames}", "--output", str(output), *flags]
    if workers is not None:
        command += ["--workers", str(workers)]
    started = time.perf_counter()
    result = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed: {result.stderr.strip()[-500:]}")
    return seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    parser.add_argument("--scene", default="cornell_open")
    parser.add_argument("--preset", default="balanced")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        shot = make_shot(args.scene, args.frames, folder)
        flags = ["--backend", "cpu", *preset_flags(args.preset)]
        print(f"farm bench: {args.scene}, {args.frames} frames, a new sun every frame, {args.preset} preset: {' '.join(flags)}",
              flush=True)
        rows = [("one process (no cluster)", None)] + [(f"local cluster, {n} worker(s)", int(n)) for n in args.workers.split(",")]
        baseline = None
        for label, workers in rows:
            seconds = bake(shot, args.frames, folder / f"out_{workers}", flags, workers)
            rate = args.frames / seconds * 60.0
            baseline = baseline or rate
            print(f"{label:28s} {seconds:7.1f} s  {rate:6.2f} frames/min  x{rate / baseline:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

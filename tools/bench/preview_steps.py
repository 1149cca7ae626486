"""The live preview's refinement on a propagating transport, engine only: it prints numbers and
asserts nothing.

    python -m tools.bench.preview_steps [--transport ordinates] [--scenes cornell_open,...] [--backends cpu]
        [--final-resolution 32] [--quick]

For each sample scene and backend, with one stage cache (cache.py) as the add-on keeps one, the
steps auto-update bakes after a change with the add-on's defaults for these transports (the
add-on's own schedule, addon.preview_schedule: Preview Resolution 16, Preview Iterations 8,
Preview Shadow Map 256, one bounce; each next step doubles them up to the final settings,
whose bounces are 'auto'),
then the first step again after the sun turns 3 and 6 degrees: what the cache gives back there
('reused': the occlusion and the lookup's surface pieces do not depend on the sun). Per step:
wall seconds of bake() and its stages' seconds. Convergence stops propagation at 1% of the flux
still to come (converge_fraction 0.01, the planner's).
"""

from __future__ import annotations

import argparse
import math
import tempfile
from types import SimpleNamespace

from addon.engine import SceneData, Settings, Sun, bake
from addon.engine.cache import StageCache
from addon.preview_schedule import PREVIEW_DEFAULTS, refinement_steps
from sample_scenes import procedural

SUN_TURNS_DEGREES = (3.0, 6.0)


def refinement(transport: str, final_resolution: int) -> list[dict]:
    """The steps of the add-on's schedule for its default preview settings, Auto Bounces and a
    final bake of `final_resolution` cells, 2x as many iterations and a 1024 shadow map."""
    lpv = SimpleNamespace(**PREVIEW_DEFAULTS, resolution=final_resolution, iterations=2 * final_resolution, rsm_size=1024,
                          bounces_auto=True)
    return refinement_steps(lpv, transport)


def turned(scene: SceneData, degrees: float) -> SceneData:
    """The scene with its first sun turned about Z."""
    sun = scene.suns[0]
    a = math.radians(degrees)
    x, y, z = sun.direction
    direction = (x * math.cos(a) - y * math.sin(a), x * math.sin(a) + y * math.cos(a), z)
    return SceneData(scene.triangles, scene.albedo, Sun(direction, sun.irradiance))


def run(name: str, transport: str, backend: str, final_resolution: int) -> None:
    sample = procedural.load(name)
    cache = StageCache(tempfile.mkdtemp(prefix="lpv_preview_steps_"))
    steps = refinement(transport, final_resolution)
    plan = [(0.0, k, step) for k, step in enumerate(steps)] + [(d, 0, steps[0]) for d in SUN_TURNS_DEGREES]
    for degrees, k, step in plan:
        # The add-on applies a step's overrides to scene.lpv's settings: Auto Bounces where a step names none.
        step = {"bounces": "auto", **step}
        settings = Settings(bounds=sample.bounds, backend=backend, transport=transport, converge_fraction=0.01, **step)
        volume = bake(turned(sample.scene, degrees), settings, cache=cache)
        seconds = volume.stats["seconds"]
        stages = ", ".join(f"{stage} {value:.2f}" for stage, value in seconds.items() if stage != "total" and isinstance(value, float))
        print(f"{name:13s} {transport} {backend} sun +{degrees:g} deg, step {k + 1}/{len(steps)} "
              f"{step['resolution']}^3 it {step['iterations']} rsm {step['rsm_size']} bounces {step['bounces']}: "
              f"{seconds['total']:.2f} s ({stages}); reused {', '.join(volume.report.reused) or 'nothing'}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transport", default="ordinates", choices=("ordinates", "lpv"))
    parser.add_argument("--scenes", default="cornell_open,window_room,plane_room")
    parser.add_argument("--backends", default="cpu")
    parser.add_argument("--final-resolution", type=int, default=32)
    parser.add_argument("--quick", action="store_true", help="one scene, the final at 16^3 (a smoke run)")
    args = parser.parse_args(argv)
    scenes = ["cornell_open"] if args.quick else args.scenes.split(",")
    final = 16 if args.quick else args.final_resolution
    for name in scenes:
        for backend in args.backends.split(","):
            run(name, args.transport, backend, final)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

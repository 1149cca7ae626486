"""The main job: bake every sample scene with the engine and render it before and after the bake.

    .venv/bin/python scripts/main_job.py [--scene NAME] [--backend auto|gpu|cpu] [--output out/]

For each scene it writes, into the output folder:
    <scene>_before.png    direct sun only
    <scene>_after.png     direct sun + the light volume's indirect light, same exposure as before
    <scene>_indirect.png  the indirect irradiance alone, in false colour with a scale in W/m^2
    <scene>.npz           the baked LightVolume (LightVolume.load reads it back)
and prints one line per scene: backend, seconds per bake stage, flux injected, and the ratio of
mean indirect to mean direct irradiance over the pixels that see a surface.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))  # run as a script from anywhere: the packages live at the root

import numpy as np  # noqa: E402

from addon.engine import Settings, bake  # noqa: E402
from addon.engine.bake import STAGES  # noqa: E402
from addon.engine.settings import BACKENDS  # noqa: E402
from sample_scenes import raycast  # noqa: E402
from sample_scenes.procedural import SCENES, SampleScene, load  # noqa: E402

BAKE_RESOLUTION = 32
BAKE_ITERATIONS = 32
RSM_SIZE = 512


def run_scene(sample: SampleScene, backend: str, output: Path) -> str:
    """Bake, render and save one scene; returns its summary line."""
    settings = Settings(
        resolution=BAKE_RESOLUTION,
        iterations=BAKE_ITERATIONS,
        rsm_size=RSM_SIZE,
        bounds=sample.bounds,
        backend=backend,
    )
    volume = bake(sample.scene, settings)
    volume.save(output / f"{sample.name}.npz")

    render_start = time.perf_counter()
    hits = raycast.trace_camera(sample.scene, sample.camera)
    direct = raycast.direct_irradiance(sample.scene, hits)
    indirect = np.zeros_like(direct)
    indirect[hits.hit] = volume.irradiance(hits.position[hits.hit], hits.normal[hits.hit])
    before = raycast.shade(hits.albedo, direct)
    after = raycast.shade(hits.albedo, direct, indirect)
    # One exposure for both images, so that the difference between them is the bounce light.
    exposure = raycast.exposure_for(after, hits.hit)
    raycast.write_png(output / f"{sample.name}_before.png", raycast.tone_map(before, exposure))
    raycast.write_png(output / f"{sample.name}_after.png", raycast.tone_map(after, exposure))
    raycast.write_false_colour_png(
        output / f"{sample.name}_indirect.png",
        raycast.luminance(indirect),
        hits.hit,
        label="indirect irradiance (W/m², luminance)",
        title=f"{sample.name}: light volume only",
    )
    render_seconds = time.perf_counter() - render_start

    stats = volume.stats
    stage_seconds = " ".join(f"{stage}={stats['seconds'][stage]:.2f}s" for stage in STAGES)
    injected = " ".join(f"{watts:.3f}" for watts in stats["flux"]["injected"])
    mean_direct = raycast.luminance(direct[hits.hit]).mean() if hits.hit.any() else 0.0
    mean_indirect = raycast.luminance(indirect[hits.hit]).mean() if hits.hit.any() else 0.0
    ratio = mean_indirect / mean_direct if mean_direct > 0.0 else float("nan")
    return (
        f"{sample.name}: backend={stats['backend']} {stage_seconds} bake={stats['seconds']['total']:.2f}s "
        f"flux_injected_rgb=({injected}) W indirect/direct={ratio:.3f} render={render_seconds:.2f}s"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", choices=sorted(SCENES), help="bake only this scene (default: all)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "out")
    args = parser.parse_args(argv)
    names = [args.scene] if args.scene else list(SCENES)
    start = time.perf_counter()
    current = None
    try:
        args.output.mkdir(parents=True, exist_ok=True)
        for current in names:
            print(run_scene(load(current), args.backend, args.output), flush=True)
    except Exception as exc:  # the job's contract: one line, non-zero exit status
        where = f" ({current})" if current else ""
        message = " ".join(str(exc).split())  # keep it to one line
        print(f"main_job failed{where}: {type(exc).__name__}: {message}", file=sys.stderr)
        return 1
    print(f"wrote {len(names)} scene(s) to {args.output} in {time.perf_counter() - start:.1f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

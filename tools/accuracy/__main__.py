"""`python -m tools.accuracy`: what accuracy costs in time, against Cycles, on the sample scenes.

    python -m tools.accuracy                 # the full sweep -> docs/accuracy/ (about an hour here)
    python -m tools.accuracy --quick --output /tmp/acc   # a few points on tiny references (CI)
    python -m tools.accuracy --planner       # the bake planner against the Final preset -> planner.md, planner.json

For each sample scene (sample_scenes/<name>.blend, its camera and its "LPV Bounds" empty): the
Cycles reference (cached under --cache), Cycles at low sample counts as a peer (EEVEE's volume
probe bakes several bounces and cannot bake one: it is compared with Cycles' multi-bounce
reference by tools.accuracy.bounces instead), then every sweep point baked through the engine API and sampled at the reference's
positions and normals. Writes accuracy.csv (every row), accuracy.md (one table per scene and the
presets), accuracy.png (error versus time, Pareto front marked) and <scene>_strip.png (reference |
LPV at the "final" preset | relative error, written with sources.md, the error-source
measurements), and prints one progress line per step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

REPO_ROOT = Path(__file__).resolve().parents[2]
SCENES = ("cornell_open", "window_room", "courtyard", "plane_room", "sealed_room", "atrium")
QUICK_SCENES = SCENES[:3]  # --quick's: the tool's every path on small scenes (CI time)


def parse(argv):
    parser = argparse.ArgumentParser(prog="python -m tools.accuracy", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a few points on tiny references (what CI runs)")
    parser.add_argument("--scenes", help="comma-separated sample scene names (default: all six; with --quick the first three)")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "accuracy")
    parser.add_argument("--cache", type=Path, default=REPO_ROOT / "out" / "accuracy_cache",
                        help="where references are cached (keyed by a hash of the .blend and the render settings)")
    parser.add_argument("--width", type=int, help="reference width in pixels (default 240, quick 32)")
    parser.add_argument("--height", type=int, help="reference height (default 180, quick 24)")
    parser.add_argument("--samples", type=int, help="reference samples per render, two renders (default 1024, quick 16)")
    parser.add_argument("--backend", choices=("gpu", "cpu"), default="gpu", help="backend of the sweep's main rows")
    parser.add_argument("--repeats", type=int,
                        help="bakes per point whose median time is reported (default 3; --planner 5, with --quick 1)")
    parser.add_argument("--only-peers", action="store_true", help="measure the peers only (no LPV points)")
    parser.add_argument("--only-sources", action="store_true",
                        help="only the error-source measurements (sources.md): the floor's self-illumination and each "
                             "preset's error split by surface orientation")
    parser.add_argument("--planner", action="store_true",
                        help="only the planner check (planner.md, planner.json): the planner's bake against the Final "
                             "preset's, error and seconds per scene, and which decision causes a miss")
    parser.add_argument("--merge", type=Path, nargs="+",
                        help="no measuring: write the reports into --output from these rows.json files "
                             "(e.g. a sweep and a peers-only run), later files replacing earlier rows of the same scene, method and label")
    return parser.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse(argv)
    width = args.width or (32 if args.quick else 240)
    height = args.height or (24 if args.quick else 180)
    samples = args.samples or (16 if args.quick else 1024)
    if args.repeats is None:
        args.repeats = (1 if args.quick else 5) if args.planner else 3
    try:
        if args.merge:
            merge(args.merge, args.output)
        elif args.planner:
            planner_check(args, width, height, samples)
        elif args.only_sources:
            error_sources(args, width, height, samples)
        else:
            run(args, width, height, samples)
    except Exception as exc:  # one line for the user; the traceback is not what they need
        print(f"accuracy failed: {type(exc).__name__}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    return 0


def scene_names(args) -> list[str]:
    """The --scenes list, each checked to be a sample scene."""
    scenes = [s for s in (args.scenes or ",".join(QUICK_SCENES if args.quick else SCENES)).split(",") if s]
    unknown = [s for s in scenes if not (REPO_ROOT / "sample_scenes" / f"{s}.blend").exists()]
    if unknown:
        raise ValueError(f"no sample scene named {', '.join(unknown)}")
    return scenes


def sweep_backend(args) -> str:
    """--backend, or numpy where the GPU backend was asked for and no OpenGL 4.3 context exists."""
    from addon.engine import backends

    if args.backend == "gpu" and backends.gpu_backend() is None:
        print("no OpenGL 4.3 context: the sweep's main rows run on numpy", flush=True)
        return "cpu"
    return args.backend


def run(args, width: int, height: int, samples: int) -> None:
    import bpy

    from tools.accuracy import reference as reference_module
    from tools.accuracy import sweep

    scenes = scene_names(args)
    backend = sweep_backend(args)
    points = sweep.quick_points(backend) if args.quick else sweep.full_points(backend)
    peer_samples = (1, 4) if args.quick else (1, 2, 4, 8, 16, 32, 64, 128)
    args.output.mkdir(parents=True, exist_ok=True)
    rows: list[sweep.Row] = []
    started = time.perf_counter()
    for scene_index, name in enumerate(scenes):
        scene_data, bounds, ref = _open_with_reference(name, args.cache, width, height, samples)
        pixels = sweep.ScenePixels.from_reference(ref)
        _log(name)(f"{pixels.position.shape[0]} surface pixels; reference noise "
                   f"{100 * pixels.compare(pixels.indirect).reference_noise_rrmse:.2f}%")

        def cycles_render(peer_samples_count, seed, scene=bpy.context.scene):
            arrays, seconds = reference_module.render_passes(scene, width, height, peer_samples_count, seed)
            return math.pi * arrays["diffuse_indirect"], seconds

        rows += sweep.cycles_peer_rows(name, cycles_render, ref.surface, pixels, peer_samples)
        for index, point in enumerate([] if args.only_peers else points):
            repeats = args.repeats if sweep.expected_seconds(point) < 10.0 else 1
            row = sweep.measure_point(name, scene_data, bounds, point, pixels, repeats)
            rows.append(row)
            m = row.metrics
            _log(name)(f"[{index + 1}/{len(points)}] {point.family}: {point.label}: {row.seconds:.3f} s, "
                       f"rel. RMSE {100 * m.rrmse:.1f}%, bias {100 * m.bias:+.1f}%, image {100 * m.image_rrmse:.1f}% "
                       f"(no indirect {100 * m.image_rrmse_no_indirect:.1f}%)  [{time.perf_counter() - started:.0f} s]")
        _log(name)(f"done ({scene_index + 1}/{len(scenes)} scenes)")
        # Rows so far, after every scene: a crash later costs only the scenes not yet done.
        (args.output / "rows.partial.json").write_text(json.dumps({"rows": [r.to_json() for r in rows]}))
    run_info = {"width": width, "height": height, "samples": samples, "points": len(points), "scenes": scenes,
                "seconds": round(time.perf_counter() - started), "quick": args.quick, "only_peers": args.only_peers,
                "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {_device(backend)}"}
    (args.output / "rows.json").write_text(json.dumps({"run": run_info, "rows": [r.to_json() for r in rows]}, indent=0))
    (args.output / "rows.partial.json").unlink(missing_ok=True)
    write_reports(rows, run_info, args.output)
    if not args.only_peers:
        error_sources(args, width, height, samples)


def error_sources(args, width: int, height: int, samples: int) -> None:
    """sources.md: the measurements that say which error source dominates (sources.py)."""
    import numpy as np

    from addon.engine import bake
    from tools.accuracy import report, sources, sweep

    scenes = scene_names(args)
    backend = sweep_backend(args)
    args.output.mkdir(parents=True, exist_ok=True)
    lines = ["### Near-field self-illumination (lattice diffusion)", "",
             "An 8 m sunlit floor, an upward-facing receiver on it (exact indirect irradiance: 0), "
             "iterations = resolution, `tools/accuracy/sources.py`. E_up / (ρS):", "",
             "| resolution | floor centre | halfway to the edge |", "|---|---|---|"]
    resolutions = (8,) if args.quick else (16, 32, 64)
    for resolution, (centre, halfway) in sources.floor_self_illumination(resolutions, backend=backend).items():
        lines.append(f"| {resolution}³ | {centre:.3f} | {halfway:.3f} |")
    lines += ["", "### Where each preset's error sits", "",
              "Share of the squared error of indirect irradiance, share of the pixels, and bias, by the way the "
              "surface faces:", "",
              "| scene | preset | facing up | vertical | facing down |", "|---|---|---|---|---|"]
    for name in scenes:
        scene_data, bounds, ref = _open_with_reference(name, args.cache, width, height, samples)
        pixels = sweep.ScenePixels.from_reference(ref)
        variants = dict(sweep.PRESETS)
        if sweep.PRESETS["final"].transport == "lpv":  # what these change is the 'lpv' transport's; on 'rays' they bake Final again
            variants["final, no occlusion"] = dataclasses.replace(sweep.PRESETS["final"], occlusion=False)
            variants["final, cosine (classic)"] = dataclasses.replace(sweep.PRESETS["final"], reemission="cosine")
        if args.quick:  # every path of the tool at CI cost: tiny bakes (the full run measures the presets)
            variants = {k: dataclasses.replace(p, probe_budget=500, rays=32) if p.transport == "rays" else
                        dataclasses.replace(p, resolution=8, iterations=8, rsm_size=128) for k, p in variants.items()}
        for preset, point in variants.items():
            volume = bake(scene_data, dataclasses.replace(point, backend=backend).settings(bounds))
            estimate = volume.irradiance(pixels.position, pixels.normal).astype(np.float64)
            split = sources.error_by_orientation(estimate, pixels.indirect, pixels.normal)
            if preset == "final":  # the image strip: reference | LPV | relative error
                report.image_strip(ref.indirect_irradiance, _image_of(volume, ref), ref.surface,
                                   f"{name}: final preset, {point.label} ({volume.stats['grid']['dims']} cells)",
                                   args.output / f"{name}_strip.png")
            cells = [f"{100 * split[k][0]:.0f}% of error, {100 * split[k][1]:.0f}% of pixels, bias {_signed_pct(split[k][2])}"
                     if k in split else "no pixels" for k in sources.ORIENTATIONS]
            lines.append(f"| {name} | {preset} | {' | '.join(cells)} |")
    (args.output / "sources.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output / 'sources.md'}", flush=True)


def planner_check(args, width: int, height: int, samples: int) -> None:
    """planner.md and planner.json: the bake planner against the Final preset (planner_check.py),
    on the cached references (rendered only where the cache has none)."""
    from tools.accuracy import planner_check as check
    from tools.accuracy import sweep

    scenes = scene_names(args)
    backend = sweep_backend(args)
    started = time.perf_counter()
    rows = []
    for name in scenes:
        scene_data, bounds, ref = _open_with_reference(name, args.cache, width, height, samples)
        pixels = sweep.ScenePixels.from_reference(ref)
        rows += check.measure_scene(name, scene_data, bounds, pixels, backend, args.repeats,
                                    focus_planes=_camera_focus_planes(), log=_log(name))
    command = "python -m tools.accuracy --planner" + (" --quick" if args.quick else "")
    run_info = {"command": command, "width": width, "height": height, "samples": samples, "scenes": scenes,
                "repeats": args.repeats, "quick": args.quick, "seconds": round(time.perf_counter() - started),
                "backend_name": _device(backend) if backend == "cpu" else f"GPU backend, {_device(backend)}",
                "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {_device(backend)}"}
    md, js = check.write(rows, run_info, args.output)
    print(check.summary_table(check.summary(rows)), end="", flush=True)
    print(f"wrote {md}, {js.name}", flush=True)


def _camera_focus_planes():
    """The open scene's camera frustum as Settings.focus_planes (the add-on's Limit to Camera), or None."""
    import bpy

    from addon.blender import camera
    from addon.engine import SceneError

    try:
        return camera.camera_focus_planes(bpy.context.scene)
    except SceneError:
        return None


def _signed_pct(value: float) -> str:
    return f"{100 * value:+.0f}%" if math.isfinite(value) else "— (no reference light)"


def write_reports(rows, run_info: dict, output: Path) -> None:
    from tools.accuracy import report

    report.write_csv(rows, output / "accuracy.csv")
    scenes = list(dict.fromkeys(r.scene for r in rows))
    header = (f"Sweep against Cycles ({run_info['width']}x{run_info['height']} px, 2 x {run_info['samples']} spp "
              f"per reference) on {run_info['machine']}: `python -m tools.accuracy{' --quick' if run_info['quick'] else ''}`, "
              f"{run_info['seconds']} s. Seconds are median bake times per stage; relative errors over the "
              f"surface pixels (metrics in `tools/accuracy/metrics.py`).\n\n")
    body = report.presets_table(rows) + "\n" + "\n".join(report.markdown_table(rows, name) for name in scenes)
    (output / "accuracy.md").write_text(header + body)
    report.plot(rows, output / "accuracy.png")
    print(f"wrote {output / 'accuracy.csv'}, accuracy.md, accuracy.png, rows.json", flush=True)


def merge(paths, output: Path) -> None:
    from tools.accuracy.sweep import Row

    rows: dict = {}
    run_info = None
    for path in paths:
        data = json.loads(Path(path).read_text())
        if run_info is None or not data["run"].get("only_peers"):
            run_info = data["run"]
        for row in map(Row.from_json, data["rows"]):
            rows[(row.scene, row.method, row.family, row.label)] = row
    output.mkdir(parents=True, exist_ok=True)
    write_reports(list(rows.values()), run_info, output)


def _open_with_reference(name: str, cache: Path, width: int, height: int, samples: int):
    """Open sample scene `name`; its engine input (SceneData, bounds) and its Cycles reference."""
    import bpy

    import addon
    from tools.accuracy import reference as reference_module

    blend = REPO_ROOT / "sample_scenes" / f"{name}.blend"
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    addon.register()
    try:
        scene_data, bounds = _engine_input(bpy.context.scene)
        ref = reference_module.cached_reference(blend, width, height, samples, cache, log=_log(name))
    finally:
        addon.unregister()
    return scene_data, bounds, ref


def _engine_input(scene):
    """The engine input exactly as Bake LPV reads it, bounds from the scene's "LPV Bounds" empty."""
    import bpy

    from addon.blender import extract

    lpv = scene.lpv
    lpv.bounds_mode, lpv.bounds_object = "OBJECT", bpy.data.objects["LPV Bounds"]
    extraction = extract.extract(bpy.context.evaluated_depsgraph_get())
    return extraction.scene, extract.volume_bounds(lpv, extraction)


def _image_of(volume, ref):
    import numpy as np

    image = np.zeros(ref.surface.shape + (3,), dtype=np.float64)
    image[ref.surface] = volume.irradiance(ref.position[ref.surface], ref.normal[ref.surface])
    return image


def _device(backend: str) -> str:
    from addon.engine import backends

    if backend == "cpu":
        return "numpy backend"
    gpu = backends.gpu_backend()
    return getattr(gpu, "device", None) or "GPU backend"


def _log(scene_name):
    def log(message):
        print(f"{scene_name}: {message}", flush=True)

    return log


if __name__ == "__main__":
    sys.exit(main())

"""The GPU propagation kernels against the memory-bandwidth limit. It prints numbers and asserts
nothing.

    python -m tools.bench.kernels [--grids 64,128] [--kernels buffer,tiled,buffer-half,tiled-half]
                                  [--iterations 8] [--repeats 5] [--peak-gbps X] [--json PATH]

For every grid and kernel (propagate.GPU_KERNELS: the same maths, read from the storage buffer or
from shared-memory tiles, with float32 or 16-bit states between steps) it times `iterations` steps
of a real bake's light (the engine benchmark's sunlit room, RSM 512^2, occlusion on, the default
re-emission), one ctx.finish after the last step, and reports:
- ms per step (wall clock, and the GPU's own time from a timer query where the driver has one) and
  cells x steps per second;
- GB/s against the traffic model (tools.bench.engine.step_traffic: the bytes a step must move with ideal caching);
- that as a fraction of the device's copy bandwidth, measured in the same run (a buffer-to-buffer
  copy of >= 256 MB: 2 bytes moved per byte copied), and of the nominal DRAM bandwidth where the
  card is known (NOMINAL_DRAM_GBPS) or given with --peak-gbps;
- how far each kernel's accumulated volume is from the 'buffer' kernel's (the 16-bit error).

On Mesa llvmpipe the "device" is this machine's CPU cores, and propagation there is bound by
arithmetic, not memory: the fractions mean something on a real GPU (tools/gpu_bench.sh).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from addon.engine import propagate
from addon.engine.backends import GpuBackend
from addon.engine.gl import get_gpu
from addon.engine.grid import make_grid
from tools.bench.engine import (
    FLOAT32,
    OCCLUSION,
    REEMISSION,
    bench_scene,
    bytes_per_cell_step,
    cpu_model,
    finish_report,
    load_average,
    run_geometry,
    run_rsm,
)

# Nominal DRAM bandwidth (GB/s, 1e9 B/s) of cards this project has been lent, by a substring of
# GL_RENDERER, from NVIDIA's data sheets: H100 SXM5 80 GB HBM3 3.35 TB/s, H100 PCIe 2.0 TB/s,
# H200 141 GB HBM3e 4.8 TB/s. The first matching entry wins (so the more specific comes first).
NOMINAL_DRAM_GBPS = (("H100 PCIe", 2000.0), ("H100", 3350.0), ("H200", 4800.0))
COPY_BYTES = 256 * 2**20
DEFAULT_GRIDS = (64, 128)
DEFAULT_ITERATIONS = 8
DEFAULT_REPEATS = 5
RSM_SIZE = 512


def nominal_bandwidth_gbps(renderer: str):
    for name, gbps in NOMINAL_DRAM_GBPS:
        if name in renderer:
            return gbps
    return None


def copy_bandwidth_gbps(ctx, nbytes: int, repeats: int = 5) -> float:
    """Bytes read + written per second by a buffer-to-buffer copy on the device (best of repeats)."""
    source, target = ctx.buffer(reserve=nbytes), ctx.buffer(reserve=nbytes)
    try:
        source.clear()
        ctx.copy_buffer(target, source)  # untimed: first touch
        ctx.finish()
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            ctx.copy_buffer(target, source)
            ctx.finish()
            best = min(best, time.perf_counter() - start)
        return 2.0 * nbytes / best / 1e9
    finally:
        source.release()
        target.release()


def light_of_the_bench_scene(backend: GpuBackend, n: int):
    """(grid, injected buffer, transmittance buffers) of the engine benchmark's room at n^3."""
    scene, bounds = bench_scene()
    grid = make_grid(*bounds, n)
    rsm_map = run_rsm(backend, scene, grid, RSM_SIZE)
    injected, _ = backend.inject([rsm_map], grid)
    backend.release(rsm_map)
    return grid, injected, run_geometry(backend, scene, grid)


# A GL timer query's elapsed time is kept only above this per step: Mesa llvmpipe answers 1 ns for
# any work (it has no GPU clock), a real GPU's step takes microseconds at least.
PLAUSIBLE_QUERY_S = 1e-6


def time_kernel(backend: GpuBackend, kernel: str, grid, injected, transmittance, iterations: int, repeats: int):
    """(wall seconds of `iterations` steps per run, the GPU's own seconds per run from a
    GL_TIME_ELAPSED query or None where the driver gives no plausible figure, accumulated volume
    of the last run). The injected state is copied for each run (a run consumes its input) and the
    pass before the first step runs outside the timer."""
    ctx = backend.gpu.ctx
    peak = propagate.state_peak(backend.read_grid(injected, grid, 4))
    samples, gpu_samples, accumulated = [], [], None
    query = ctx.query(time=True)
    for _ in range(repeats + 1):  # the first run is a warm-up (compilation, first touch)
        copy = ctx.buffer(reserve=injected.size)
        ctx.copy_buffer(copy, injected)
        run = propagate.PropagationGpu(backend.gpu, grid, copy, transmittance, REEMISSION, kernel, injected_peak=peak)
        try:
            ctx.finish()
            start = time.perf_counter()
            with query:
                run.run(iterations)  # ends with ctx.finish()
            samples.append(time.perf_counter() - start)
            gpu_samples.append(query.elapsed * 1e-9)
            accumulated = np.frombuffer(run.accumulated.read(), dtype=np.float32).copy()
        finally:
            run.release()
    gpu_samples = gpu_samples[1:]
    plausible = all(s > PLAUSIBLE_QUERY_S * iterations for s in gpu_samples)
    return samples[1:], (gpu_samples if plausible else None), accumulated


def relative_difference(a: np.ndarray, reference: np.ndarray) -> float:
    """Largest |a - reference| over the cells' values, relative to the reference's largest value."""
    scale = float(np.abs(reference).max())
    return float(np.abs(a.astype(np.float64) - reference).max() / scale) if scale > 0 else 0.0


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tools.bench.kernels", description=__doc__.split("\n\n")[0])
    parser.add_argument("--grids", default=",".join(map(str, DEFAULT_GRIDS)), help="comma-separated cells per side")
    parser.add_argument("--kernels", default=",".join(propagate.GPU_KERNELS), help="comma-separated propagate.GPU_KERNELS")
    parser.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="timed runs per figure (median reported)")
    parser.add_argument("--peak-gbps", type=float, default=None, help="the device's nominal DRAM bandwidth, GB/s")
    parser.add_argument("--json", metavar="PATH", help="also write every number to PATH as JSON")
    args = parser.parse_args(argv)
    args.grids = [int(g) for g in args.grids.split(",") if g.strip()]
    # 'buffer' first: the others are compared with it.
    args.kernels = sorted({k.strip() for k in args.kernels.split(",") if k.strip()}, key=lambda k: (k != "buffer", k))
    unknown = set(args.kernels) - set(propagate.GPU_KERNELS)
    if unknown:
        parser.error(f"unknown kernel(s): {', '.join(sorted(unknown))}; known: {', '.join(propagate.GPU_KERNELS)}")
    if args.iterations < 1 or args.repeats < 1 or any(g < 2 for g in args.grids):
        parser.error("--iterations and --repeats must be >= 1 and every grid >= 2 cells per side")
    return args


COLUMNS = (("grid", 7), ("kernel", 12), ("ms/step", 10), ("gpu ms", 9), ("Mcell*it/s", 11), ("B/cell/it", 10), ("GB/s", 9),
           ("of copy", 8), ("of DRAM", 8), ("max diff", 0))


def row(values) -> str:
    return "".join(str(v).ljust(width) if width else str(v) for v, (_, width) in zip(values, COLUMNS)).rstrip()


def main(argv=None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    gpu, failure = get_gpu()
    if gpu is None:
        print(f"no GPU backend: {failure}")
        return 1
    backend = GpuBackend(gpu)
    nominal = args.peak_gbps if args.peak_gbps is not None else nominal_bandwidth_gbps(gpu.renderer)
    copy_gbps = copy_bandwidth_gbps(gpu.ctx, COPY_BYTES)
    info = {"gl_renderer": gpu.renderer, "gl_version": gpu.version, "cpu": cpu_model(), "load_average_at_start": load_average(),
            "nominal_dram_gbps": nominal, "copy_gbps": copy_gbps, "iterations": args.iterations, "repeats": args.repeats,
            "occlusion": OCCLUSION, "reemission": REEMISSION, "rsm_size": RSM_SIZE}
    print("LPV propagation kernels (python -m tools.bench.kernels)")
    print(f"GL renderer: {gpu.renderer} ({gpu.version}); CPU: {info['cpu']}; load average {info['load_average_at_start']}")
    print(f"copy bandwidth measured now: {copy_gbps:.1f} GB/s (a {COPY_BYTES // 2**20} MB buffer copy, read + write); "
          f"nominal DRAM: {f'{nominal:g} GB/s' if nominal else 'unknown (--peak-gbps)'}")
    print(f"scene: the engine benchmark's room, RSM {RSM_SIZE}^2, occlusion {'on' if OCCLUSION else 'off'}, "
          f"re-emission '{REEMISSION}'; {args.iterations} steps per run, median of {args.repeats} runs after a warm-up")
    print("traffic model (bytes per cell per step, ideal caching): "
          + ", ".join(f"{k} {bytes_per_cell_step(OCCLUSION, propagate.stores_half_state(k)):g}" for k in args.kernels))
    print("ms/step: wall clock, one ctx.finish after the last step; gpu ms: the same steps by a GL_TIME_ELAPSED query "
          "('-' where the driver has no GPU clock, as llvmpipe); GB/s and the fractions use the wall clock")
    print("max diff: largest |accumulated - the 'buffer' kernel's| relative to its peak value\n")
    print(row([name for name, _ in COLUMNS]))
    results = []
    for n in args.grids:
        grid, injected, transmittance = light_of_the_bench_scene(backend, n)
        reference = None
        try:
            for kernel in args.kernels:
                samples, gpu_samples, accumulated = time_kernel(backend, kernel, grid, injected, transmittance, args.iterations, args.repeats)
                gpu_step_ms = statistics.median(gpu_samples) / args.iterations * 1e3 if gpu_samples else None
                if kernel == "buffer":
                    reference = accumulated
                step_s = statistics.median(samples) / args.iterations
                traffic = bytes_per_cell_step(OCCLUSION, propagate.stores_half_state(kernel))
                gbps = grid.cell_count * traffic / step_s / 1e9
                diff = relative_difference(accumulated, reference) if reference is not None else None
                result = {"grid": n, "cells": grid.cell_count, "kernel": kernel, "step_ms": step_s * 1e3, "samples_s": samples,
                          "gpu_step_ms": gpu_step_ms, "gpu_samples_s": gpu_samples,
                          "cell_iterations_per_s": grid.cell_count / step_s, "bytes_per_cell_step": traffic, "gb_per_s": gbps,
                          "fraction_of_copy": gbps / copy_gbps, "fraction_of_dram": gbps / nominal if nominal else None,
                          "max_relative_difference_to_buffer": diff,
                          "state_bytes": 2 * grid.cell_count * 12 * (2 if propagate.stores_half_state(kernel) else FLOAT32)}
                results.append(result)
                print(row([f"{n}^3", kernel, f"{step_s * 1e3:.4g}", f"{gpu_step_ms:.4g}" if gpu_step_ms else "-",
                           f"{grid.cell_count / step_s / 1e6:.3g}", f"{traffic:g}",
                           f"{gbps:.3g}", f"{gbps / copy_gbps:.3g}", f"{gbps / nominal:.3g}" if nominal else "-",
                           f"{diff:.1e}" if diff is not None else "-"]), flush=True)
        finally:
            backend.release(injected, transmittance)
    report = {"info": info, "results": results}
    finish_report(report, started, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())

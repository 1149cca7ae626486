"""The direction-preserving propagation's cost per step against the classic kernel's. It prints
numbers and asserts nothing.

    python -m tools.bench.ordinates [--grids 16,32] [--resolutions 2,4,6] [--steps 3] [--no-gpu]

For every grid: seconds per step of the classic kernel (propagate.step_cpu, the default
re-emission) and of the ordinates transport with 6 n^2 directions (ordinates.step_cpu), every
cell and direction lit and random face transmittances (occlusion on), on numpy and, where there
is an OpenGL 4.3 context, on the GPU (Mesa llvmpipe here: the same two cores), with each state's
bytes per cell: what the memory/accuracy curve of docs/accuracy.md weighs against.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from addon.engine import ordinates, propagate
from addon.engine.grid import make_grid


def _grid(cells: int):
    return make_grid((0.0, 0.0, 0.0), (float(cells),) * 3, cells)


def _transmittance(grid, seed: int = 0) -> list[np.ndarray]:
    """The classic list of random transmittances in [0.5, 1]: (5, ...) per axis, that axis one shorter."""
    rng = np.random.default_rng(seed)
    out = []
    for axis in range(3):
        shape = [5] + list(grid.shape_zyx)
        shape[3 - axis] -= 1
        out.append(rng.uniform(0.5, 1.0, shape).astype(np.float32))
    return out


def ordinates_seconds_per_step(n: int, cells: int, gpu_backend=None, steps: int = 3) -> float:
    directions = ordinates.cube_directions(n)
    grid = _grid(cells)
    source = np.ones(ordinates.state_shape(grid, directions), dtype=np.float32)
    transmittance = _transmittance(grid)
    if gpu_backend is None:
        ordinates.step_cpu(source, transmittance, grid, directions)  # warm the caches
        start = time.perf_counter()
        ordinates.propagate_cpu(source, transmittance, grid, steps, directions)
        return (time.perf_counter() - start) / steps
    run = ordinates.OrdinatesGpu(gpu_backend.gpu, grid, source, transmittance, directions)
    try:
        run.run(1)  # compile and warm
        start = time.perf_counter()
        run.run(steps)
        return (time.perf_counter() - start) / steps
    finally:
        run.release()


def classic_seconds_per_step(cells: int, gpu_backend=None, steps: int = 3) -> float:
    grid = _grid(cells)
    rng = np.random.default_rng(1)
    state = np.zeros((3, 4) + grid.shape_zyx, dtype=np.float32)
    state[:, 0] = rng.uniform(0.5, 1.0, grid.shape_zyx)
    state[:, 1:] = 0.3 * state[:, :1] * rng.uniform(-1.0, 1.0, (3, 3) + grid.shape_zyx)
    transmittance = _transmittance(grid)
    if gpu_backend is None:
        propagate.step_cpu(state, transmittance)
        start = time.perf_counter()
        propagate.propagate_cpu(state, transmittance, steps)
        return (time.perf_counter() - start) / steps
    buffers = gpu_backend.upload_transmittance(transmittance, grid)
    try:
        gpu_backend.propagate(gpu_backend.upload_grid(state), buffers, grid, 1)  # compile and warm (the run takes the buffer)
        injected = gpu_backend.upload_grid(state)
        start = time.perf_counter()
        gpu_backend.propagate(injected, buffers, grid, steps)
        return (time.perf_counter() - start) / steps
    finally:
        gpu_backend.release(buffers)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grids", default="16,32")
    parser.add_argument("--resolutions", default="2,4,6")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--no-gpu", action="store_true")
    args = parser.parse_args(argv)
    device = None
    if not args.no_gpu:
        from addon.engine.backends import gpu_backend

        device = gpu_backend()
    backends = [("numpy", None)] + ([(device.device, device)] if device is not None else [])
    print("| grid | backend | kernel | bytes per cell per state | s per step | vs classic |")
    print("|---|---|---|---|---|---|")
    for cells in (int(c) for c in args.grids.split(",")):
        for name, backend in backends:
            classic = classic_seconds_per_step(cells, backend, args.steps)
            print(f"| {cells}^3 | {name} | classic (band 0+1 SH) | 48 | {classic:.4f} | 1.00 |", flush=True)
            for n in (int(r) for r in args.resolutions.split(",")):
                seconds = ordinates_seconds_per_step(n, cells, backend, args.steps)
                print(f"| {cells}^3 | {name} | ordinates, {6 * n * n} directions | {72 * n * n} | {seconds:.4f} | "
                      f"{seconds / classic:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

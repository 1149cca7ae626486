"""Benchmark of the bake's stages on both backends. It prints numbers and asserts nothing.

    python -m tools.bench.engine [--quick] [--backends cpu,gpu] [--grids 16,32,64,128]
                                 [--repeats 5] [--stage-budget 90] [--json PATH]
    python -m tools.bench.engine --scaling [--quick] [--backends cpu,gpu] [--repeats 3] [--json PATH]

Every stage is timed by calling the backend's stage method directly, the way bake.py strings them
together, so that no full cartesian product has to be baked: geometry is timed once per grid, RSM
and injection once per grid and RSM size, propagation once per grid and iteration count (on the
injection of the smallest RSM size: propagation does the same work whatever the light is).

Repeats: each figure is the median of --repeats runs, but one measurement (all runs of one stage at
one size) stops adding runs once the next would take it past --stage-budget seconds (never below
one run), and a propagation whose single run would not fit in the budget is not run: its time is
extrapolated from the shortest iteration count as t(short) + (extra steps) x (median step time).
Both cases are marked in the table, so that the numpy backend at 128^3, which costs about ten
seconds per step on a 2-core machine, does not turn a benchmark into an afternoon.

--scaling prints how a whole bake grows along three axes, one at a time: grid size (16^3 to 256^3,
the room scene, 8 iterations, RSM 512^2), RSM size (256^2 to 4096^2, grid 32^3) and triangle count
(1e3 to 1e7, a tessellated heightfield, grid 32^3, RSM 512^2), with the fitted growth exponent of
every stage. Each point runs in a fresh subprocess (see scaling_point) that reports seconds per
stage and its peak memory growth, measured as resident set size: the peak (VmHWM, reset before each
bake) minus the resident size before the bake. On Mesa llvmpipe the GPU buffers are process memory,
so they are in that figure; on a discrete GPU they would not be (memory.estimate_bake_bytes, printed
beside it, counts them).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from addon.engine import memory, occlusion, rsm
from addon.engine.backends import CpuBackend, GpuBackend
from addon.engine.gl import get_gpu
from addon.engine.grid import Grid, make_grid
from addon.engine.propagate import PropagationGpu
from addon.engine.scene import SceneData, Sun
from addon.engine.settings import DEFAULT_REEMISSION, Settings

DEFAULT_GRIDS = (16, 32, 64, 128)
QUICK_GRIDS = (16, 32)
DEFAULT_REPEATS = 5
QUICK_REPEATS = 2
DEFAULT_STAGE_BUDGET_S = 90.0
RSM_SIZES = (512, 1024)
ITERATION_COUNTS = (8, 32)
OCCLUSION = True  # the default setting; the traffic model below includes its transmittance reads
REEMISSION = DEFAULT_REEMISSION  # what a user gets; docs/benchmarks.md says which mode each table measured

FLOAT32 = 4
FLOAT64 = 8
MB = 1e6

# --- memory traffic model of one propagation step ---------------------------------------------
# Bytes one cell moves per step on the GPU (propagate.comp, one dispatch per step), the figure the
# GB/s columns divide by. Ideal caching: a cell's state is counted once, although up to 6 gathering
# neighbours read it. A '-half' kernel stores the state between steps as 16-bit floats.
STATE_VALUES = 12
REPORT_FLOATS_PER_GROUP = PropagationGpu.REPORT_STRIDE  # read + written per work group of 64 cells


def step_traffic(occlusion_on: bool, half_state: bool = False) -> tuple[tuple[str, float], ...]:
    state = STATE_VALUES * (2 if half_state else FLOAT32)
    kind = "16-bit" if half_state else "float32"
    parts = (
        (f"read the 12-value {kind} state", state),
        ("read the 3-float outflow scale", 3 * FLOAT32),
        (f"write the 12-value {kind} new state", state),
        ("write the new state's 3-float outflow scale", 3 * FLOAT32),
        ("read + write the 12-float accumulated volume", 2 * STATE_VALUES * FLOAT32),
        ("read + write the work group's report (12 floats per 64 cells)", 2 * REPORT_FLOATS_PER_GROUP * FLOAT32 / 64),
    )
    if occlusion_on:
        parts += (("read 15 transmittance floats (5 per face, 3 face arrays)", 15 * FLOAT32),)
    return parts


def bytes_per_cell_step(occlusion_on: bool, half_state: bool = False) -> float:
    return sum(nbytes for _, nbytes in step_traffic(occlusion_on, half_state))


# --- the main arrays, per backend -------------------------------------------------------------


@dataclass(frozen=True)
class ArraySpec:
    name: str
    values: int  # per element
    value_bytes: int
    element: str  # 'cell', 'corner' (geometry volume) or 'face' (interior cell faces)


GPU_ARRAYS = (
    ArraySpec("state, ping (the injected buffer)", 12, FLOAT32, "cell"),
    ArraySpec("state, pong", 12, FLOAT32, "cell"),
    ArraySpec("accumulated volume", 12, FLOAT32, "cell"),
    ArraySpec("outflow scales (read + written)", 6, FLOAT32, "cell"),
    ArraySpec("face transmittance", 5, FLOAT32, "face"),
    ArraySpec("injection fixed-point sums (inject only)", 12, 8, "cell"),
    ArraySpec("geometry fixed-point sums (geometry only)", 6, 8, "corner"),
    ArraySpec("geometry volume (geometry only)", 6, FLOAT32, "corner"),
)
CPU_ARRAYS = (
    ArraySpec("injected volume", 12, FLOAT32, "cell"),
    ArraySpec("state", 12, FLOAT32, "cell"),
    ArraySpec("new state (float32 sum)", 12, FLOAT32, "cell"),
    ArraySpec("accumulated volume (float64)", 12, FLOAT64, "cell"),
    ArraySpec("outflow scale + clamp excess (float64)", 6, FLOAT64, "cell"),
    ArraySpec("face transmittance", 5, FLOAT32, "face"),
    ArraySpec("face-flux temporary (one direction)", 15, FLOAT32, "cell"),
    ArraySpec("geometry volume (float64 while splatting)", 6, FLOAT64, "corner"),
)


def element_count(grid: Grid, element: str) -> int:
    nx, ny, nz = grid.dims
    if element == "cell":
        return nx * ny * nz
    if element == "corner":
        return (nx + 1) * (ny + 1) * (nz + 1)
    return (nx - 1) * ny * nz + nx * (ny - 1) * nz + nx * ny * (nz - 1)


def array_bytes(spec: ArraySpec, grid: Grid) -> int:
    return spec.values * spec.value_bytes * element_count(grid, spec.element)


# --- the test scene ---------------------------------------------------------------------------

ROOM_SIDE = 4.0  # metres; a cube, so that resolution N gives exactly N^3 cells
ROOM_DIVISIONS = 20  # quads per side of the floor and of each wall
BOX_DIVISIONS = 6  # quads per side of each box face
SUN_DIRECTION = (0.3, 0.2, -0.9)
SUN_IRRADIANCE = (3.0, 3.0, 3.0)


def subdivided_quad(corner, edge_u, edge_v, divisions: int) -> np.ndarray:
    """The parallelogram corner + [0, 1] edge_u + [0, 1] edge_v as 2 divisions^2 triangles."""
    corner, edge_u, edge_v = (np.asarray(v, dtype=np.float64) for v in (corner, edge_u, edge_v))
    steps = np.linspace(0.0, 1.0, divisions + 1)
    points = corner + steps[:, None, None] * edge_u + steps[None, :, None] * edge_v  # (d+1, d+1, 3)
    p00, p10 = points[:-1, :-1], points[1:, :-1]
    p01, p11 = points[:-1, 1:], points[1:, 1:]
    lower = np.stack([p00, p10, p11], axis=2).reshape(-1, 3, 3)
    upper = np.stack([p00, p11, p01], axis=2).reshape(-1, 3, 3)
    return np.concatenate([lower, upper])


def box_without_bottom(lower, size, divisions: int) -> list[np.ndarray]:
    """The 5 visible faces of a box standing on the floor (its bottom would hide in the floor)."""
    (x, y, z), (sx, sy, sz) = lower, size
    ex, ey, ez = (sx, 0, 0), (0, sy, 0), (0, 0, sz)
    return [
        subdivided_quad((x, y, z + sz), ex, ey, divisions),
        subdivided_quad((x, y, z), ex, ez, divisions),
        subdivided_quad((x, y + sy, z), ex, ez, divisions),
        subdivided_quad((x, y, z), ey, ez, divisions),
        subdivided_quad((x + sx, y, z), ey, ez, divisions),
    ]


def bench_scene() -> tuple[SceneData, tuple]:
    """A sunlit room open at the front and the top: floor, 3 walls and 3 boxes. Returns the scene
    and its bounds (the room's cube)."""
    s, d = ROOM_SIDE, ROOM_DIVISIONS
    surfaces = [  # (triangles, albedo)
        (subdivided_quad((0, 0, 0), (s, 0, 0), (0, s, 0), d), (0.7, 0.7, 0.7)),  # floor
        (subdivided_quad((0, s, 0), (s, 0, 0), (0, 0, s), d), (0.8, 0.6, 0.5)),  # back wall
        (subdivided_quad((0, 0, 0), (0, s, 0), (0, 0, s), d), (0.5, 0.8, 0.5)),  # left wall
        (subdivided_quad((s, 0, 0), (0, s, 0), (0, 0, s), d), (0.5, 0.6, 0.8)),  # right wall
    ]
    boxes = [((0.5, 0.5, 0.0), (1.0, 1.0, 1.0)), ((2.3, 0.8, 0.0), (1.2, 0.8, 1.6)), ((1.0, 2.6, 0.0), (0.8, 0.8, 2.4))]
    for lower, size in boxes:
        surfaces += [(face, (0.6, 0.6, 0.6)) for face in box_without_bottom(lower, size, BOX_DIVISIONS)]
    triangles = np.concatenate([tris for tris, _ in surfaces])
    albedo = np.concatenate([np.tile(colour, (len(tris), 1)) for tris, colour in surfaces])
    sun = Sun(direction=SUN_DIRECTION, irradiance=SUN_IRRADIANCE)
    return SceneData(triangles, albedo, sun=sun), ((0.0, 0.0, 0.0), (s, s, s))


# --- the stages, as bake.py runs them ---------------------------------------------------------


def run_rsm(backend, scene: SceneData, grid: Grid, size: int):
    sun = scene.suns[0]
    view = rsm.make_view(grid, scene, sun, size)
    return backend.render_rsm(rsm.prepare_triangles(scene, sun, view), view)


def run_geometry(backend, scene: SceneData, grid: Grid):
    prepared = occlusion.prepare_triangles(scene.triangles, grid)
    blocking = backend.geometry_volume(prepared, grid)
    try:
        return backend.face_transmittance(blocking, grid)
    finally:
        backend.release(blocking)


def propagation_inputs(backend, injected) -> Callable[[], tuple]:
    """The GPU backend's propagate turns its input buffer into one of its ping-pong buffers and
    releases it, so every GPU run gets a fresh copy (made outside the timer)."""
    if not isinstance(backend, GpuBackend):
        return lambda: (injected,)
    ctx = backend.gpu.ctx

    def fresh_copy() -> tuple:
        copy = ctx.buffer(reserve=injected.size)
        ctx.copy_buffer(copy, injected)
        return (copy,)

    return fresh_copy


class StepClock:
    """The progress callback of propagate: records the duration of every step but the first of a
    run (which also holds the stage's setup). The GPU backend finishes the GPU before calling it,
    as it does in a bake, so the steps are complete when their time is taken."""

    def __init__(self) -> None:
        self.step_seconds: list[float] = []
        self._last = 0.0

    def start(self) -> None:
        self._last = time.perf_counter()

    def __call__(self, step: int, total: int) -> None:
        now = time.perf_counter()
        if step > 1:
            self.step_seconds.append(now - self._last)
        self._last = now


# --- timing -----------------------------------------------------------------------------------


def time_repeatedly(run, *, repeats: int, budget_s: float, sync, release, prepare=lambda: ()):
    """(seconds of each run, result of the last run). `prepare` makes each run's arguments outside
    the timer; `sync` waits for queued GPU work on both sides of it; earlier results are released
    before the next run so that only one is alive."""
    samples: list[float] = []
    result = None
    while len(samples) < repeats:
        if samples and sum(samples) + statistics.median(samples) > budget_s:
            break
        if result is not None:
            release(result)
        args = prepare()
        sync()
        start = time.perf_counter()
        result = run(*args)
        sync()
        samples.append(time.perf_counter() - start)
    return samples, result


@dataclass
class Measurement:
    backend: str
    resolution: int
    cells: int
    stage: str  # rsm, inject, occlusion, propagate, step, total
    variant: str = ""  # '512^2', '32 it', ...
    samples_s: list[float] = field(default_factory=list)
    rsm_size: Optional[int] = None
    iterations: Optional[int] = None
    note: str = ""  # how a figure was obtained when it is not a plain median of runs
    estimated: bool = False  # extrapolated or summed from an extrapolation
    cell_iterations_per_s: Optional[float] = None
    gb_per_s: Optional[float] = None

    @property
    def median_s(self) -> float:
        return statistics.median(self.samples_s)

    def with_throughput(self, steps_per_sample: int, traffic_per_cell_step: int) -> "Measurement":
        rate = self.cells * steps_per_sample / self.median_s
        self.cell_iterations_per_s = rate
        self.gb_per_s = rate * traffic_per_cell_step / 1e9
        return self

    def to_json(self) -> dict:
        return {**asdict(self), "median_s": self.median_s}


TABLE_COLUMNS = (("grid", 7), ("stage", 10), ("variant", 8), ("runs", 5), ("median s", 13), ("min s", 13),
                 ("Mcell*it/s", 11), ("GB/s", 8), ("note", 0))


def table_row(values) -> str:
    return "".join(str(v).ljust(width) if width else str(v) for v, (_, width) in zip(values, TABLE_COLUMNS)).rstrip()


def print_measurement(m: Measurement) -> None:
    measured = not m.estimated and m.stage != "total"
    runs = len(m.samples_s) if measured else "-"
    fmt = (lambda x: f"{x:.4f}") if m.stage != "step" else (lambda x: f"{x * 1e3:.2f} ms")
    rate = "" if m.cell_iterations_per_s is None else f"{m.cell_iterations_per_s / 1e6:.2f}"
    gbps = "" if m.gb_per_s is None else f"{m.gb_per_s:.2f}"
    marker = "*" if m.estimated else ""
    print(table_row([f"{m.resolution}^3", m.stage, m.variant, runs, fmt(m.median_s) + marker,
                     fmt(min(m.samples_s)) if measured else "", rate, gbps, m.note]), flush=True)


# --- one backend ------------------------------------------------------------------------------


class BackendBench:
    def __init__(self, backend, scene: SceneData, bounds, repeats: int, budget_s: float):
        self.backend = backend
        self.scene = scene
        self.bounds = bounds
        self.repeats = repeats
        self.budget_s = budget_s
        self.traffic = bytes_per_cell_step(OCCLUSION)
        gpu = getattr(backend, "gpu", None)
        self.sync = gpu.ctx.finish if gpu is not None else (lambda: None)
        self.results: list[Measurement] = []

    def time(self, run, **kwargs) -> tuple[list[float], object]:
        return time_repeatedly(run, repeats=self.repeats, budget_s=self.budget_s, sync=self.sync,
                               release=self.backend.release, **kwargs)

    def record(self, m: Measurement) -> Measurement:
        cut_short = m.stage not in ("step", "total") and not m.estimated and len(m.samples_s) < self.repeats
        if cut_short:
            m.note = f"budget allowed {len(m.samples_s)} of {self.repeats} runs"
        self.results.append(m)
        print_measurement(m)
        return m

    def warm_up(self) -> None:
        """One untimed small bake, so that shader compilation and first-touch costs are not timed."""
        grid = make_grid(*self.bounds, 8)
        rsm_map = run_rsm(self.backend, self.scene, grid, 64)
        injected, _ = self.backend.inject([rsm_map], grid)
        transmittance = run_geometry(self.backend, self.scene, grid)
        (state,) = propagation_inputs(self.backend, injected)()
        self.backend.propagate(state, transmittance, grid, 2, REEMISSION, lambda k, n: None)
        self.backend.release(rsm_map, injected, transmittance)
        self.sync()

    def run(self, resolutions) -> list[Measurement]:
        self.warm_up()
        print(table_row([name for name, _ in TABLE_COLUMNS]))
        print(table_row(["-" * max(width - 1, 4) for _, width in TABLE_COLUMNS]), flush=True)
        for n in resolutions:
            self.bench_grid(n)
        return self.results

    def bench_grid(self, n: int) -> None:
        backend = self.backend
        grid = make_grid(*self.bounds, n)
        base = dict(backend=backend.name, resolution=n, cells=grid.cell_count)
        samples, transmittance = self.time(lambda: run_geometry(backend, self.scene, grid))
        geometry = self.record(Measurement(**base, stage="occlusion", samples_s=samples))
        by_rsm_size = {}  # (stage, rsm size) -> Measurement
        injected_for_propagation = None
        for size in RSM_SIZES:
            variant = f"{size}^2"
            samples, rsm_map = self.time(lambda: run_rsm(backend, self.scene, grid, size))
            by_rsm_size[("rsm", size)] = self.record(Measurement(**base, stage="rsm", variant=variant, samples_s=samples, rsm_size=size))
            samples, (injected, _) = self.time(lambda: backend.inject([rsm_map], grid))
            by_rsm_size[("inject", size)] = self.record(Measurement(**base, stage="inject", variant=variant, samples_s=samples, rsm_size=size))
            backend.release(rsm_map)
            if injected_for_propagation is None:
                injected_for_propagation = injected
            else:
                backend.release(injected)
        propagation = self.bench_propagation(grid, base, injected_for_propagation, transmittance)
        backend.release(injected_for_propagation, transmittance)
        # What a bake at the default RSM size and the longest iteration count would report as total.
        size, longest = RSM_SIZES[0], propagation[-1]
        parts = [by_rsm_size[("rsm", size)], by_rsm_size[("inject", size)], geometry, longest]
        self.record(Measurement(**base, stage="total", variant=f"{size}^2", samples_s=[sum(p.median_s for p in parts)],
                                estimated=any(p.estimated for p in parts),
                                note=f"sum of medians: rsm + inject at {size}^2, geometry, propagate {longest.iterations} it"))

    def bench_propagation(self, grid: Grid, base: dict, injected, transmittance) -> list[Measurement]:
        """Propagation at every iteration count, shortest first; a longer count whose single run
        would not fit in the budget is extrapolated from the shortest one's median step time."""
        backend = self.backend
        clock = StepClock()
        prepare = propagation_inputs(backend, injected)
        measured: list[Measurement] = []
        for iterations in sorted(ITERATION_COUNTS):

            def run(state, iterations=iterations):
                clock.start()
                return backend.propagate(state, transmittance, grid, iterations, REEMISSION, clock)

            variant = f"{iterations} it"
            if measured and clock.step_seconds:
                shortest = measured[0]
                step_s = statistics.median(clock.step_seconds)
                estimate = shortest.median_s + (iterations - shortest.iterations) * step_s
                if estimate > self.budget_s:
                    note = f"extrapolated: {shortest.iterations} it median + {iterations - shortest.iterations} x median step"
                    m = Measurement(**base, stage="propagate", variant=variant, samples_s=[estimate],
                                    iterations=iterations, estimated=True, note=note)
                    measured.append(self.record(m.with_throughput(iterations, self.traffic)))
                    continue
            samples, _ = self.time(run, prepare=prepare)
            m = Measurement(**base, stage="propagate", variant=variant, samples_s=samples, iterations=iterations)
            measured.append(self.record(m.with_throughput(iterations, self.traffic)))
        if clock.step_seconds:
            step = Measurement(**base, stage="step", variant="steady", samples_s=clock.step_seconds,
                               note="one propagation step, all steps of the runs above but each run's first")
            self.record(step.with_throughput(1, self.traffic))
        return measured


# --- memory -----------------------------------------------------------------------------------


def reset_peak_rss() -> bool:
    """Linux resets the process's peak resident set when 5 is written to clear_refs; getrusage's
    ru_maxrss then reports the peak since the reset (threads that exit can keep an older peak)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _status_bytes(field: str) -> Optional[int]:
    """A `kB` field of /proc/self/status in bytes; None where there is no such file (not Linux)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def current_rss() -> Optional[int]:
    return _status_bytes("VmRSS")


def peak_rss() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # bytes on macOS, KiB elsewhere


def print_memory(backend, resolutions, bounds, peak_was_reset: bool, rss_before: Optional[int]) -> dict:
    specs = GPU_ARRAYS if isinstance(backend, GpuBackend) else CPU_ARRAYS
    grids = {n: make_grid(*bounds, n) for n in resolutions}
    names, layouts = 44, 18
    print(f"\nmain arrays of the {backend.name} backend, MB (1e6 B):")
    print("  array".ljust(names) + "layout".ljust(layouts) + "".join(f"{n}^3".rjust(10) for n in resolutions))
    table = {}
    for spec in specs:
        row = {n: array_bytes(spec, grids[n]) for n in resolutions}
        table[spec.name] = row
        layout = f"{spec.values} x {spec.value_bytes} B/{spec.element}"
        print(f"  {spec.name}".ljust(names) + layout.ljust(layouts) + "".join(f"{row[n] / MB:10.1f}" for n in resolutions))
    print("  sum (not all alive at once)".ljust(names + layouts) + "".join(f"{sum(r[n] for r in table.values()) / MB:10.1f}" for n in resolutions))
    peak = peak_rss()
    scope = "while this backend ran (peak reset before it)" if peak_was_reset else "over the whole process so far"
    before = f"; {rss_before / MB:.0f} MB resident when it started" if rss_before else ""
    print(f"peak RSS (getrusage ru_maxrss): {peak / MB:.0f} MB {scope}{before}")
    if isinstance(backend, GpuBackend):
        print("  (GPU buffers count towards RSS only where GPU memory is process memory, as on llvmpipe)", flush=True)
    return {"array_bytes": {name: {str(n): b for n, b in row.items()} for name, row in table.items()},
            "peak_rss_bytes": peak, "peak_rss_scope": scope, "rss_bytes_at_start": rss_before}


# --- the report -------------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def load_average() -> str:
    try:
        return ", ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def print_header(args, scene: SceneData, renderer: str) -> dict:
    traffic = step_traffic(OCCLUSION)
    info = {
        "cpu": f"{cpu_model()} ({os.cpu_count()} logical cores)",
        "load_average_at_start": load_average(),
        "gl_renderer": renderer,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "triangles": int(len(scene.triangles)),
        "grids": list(args.grids),
        "rsm_sizes": list(RSM_SIZES),
        "iterations": list(ITERATION_COUNTS),
        "repeats": args.repeats,
        "stage_budget_s": args.stage_budget,
        "occlusion": OCCLUSION,
        "reemission": REEMISSION,
        "bytes_per_cell_step": bytes_per_cell_step(OCCLUSION),
        "traffic_model": [{"what": what, "bytes": nbytes} for what, nbytes in traffic],
    }
    print("LPV engine benchmark (python -m tools.bench.engine)")
    print(f"CPU: {info['cpu']}; python {info['python']}, numpy {info['numpy']}")
    print(f"load average at start: {load_average()} (other processes on these cores slow every figure down)")
    print(f"GL renderer: {renderer}")
    print(f"scene: open room {ROOM_SIDE:g} m cube (floor, 3 walls, 3 boxes), {info['triangles']} triangles, "
          f"sun {SUN_DIRECTION} normalised, irradiance {SUN_IRRADIANCE} W/m^2; bounds = the room, grid N^3 cells")
    print(f"occlusion {'on' if OCCLUSION else 'off'}, re-emission '{REEMISSION}', RSM sizes {list(RSM_SIZES)}, "
          f"iterations {list(ITERATION_COUNTS)}; propagation runs on the {RSM_SIZES[0]}^2 injection")
    print(f"median of up to {args.repeats} runs per figure, each after one untimed warm-up bake; a measurement stops "
          f"adding runs once the next would pass {args.stage_budget:g} s (at least one run)")
    print("'*' = not measured: extrapolated from shorter runs, or a sum that includes such a figure")
    print("stage times are wall clock; GPU work is finished (ctx.finish) before each timer starts and stops;")
    print("propagate = backend.propagate as a bake calls it (with the per-step progress callback; the GPU backend")
    print("  reads back the injected flux before and the results after the steps); step = one steady-state step")
    print(f"propagation traffic model, bytes per cell per step ({bytes_per_cell_step(OCCLUSION):g} B in all):")
    for what, nbytes in traffic:
        print(f"  {nbytes:6.1f} B  {what}")
    print("  Mcell*it/s = cells x iterations / median time; GB/s = that x the bytes per cell per step", flush=True)
    return info


def print_ratios(results: list[Measurement], resolutions) -> dict:
    def pick(backend, stage, variant, n):
        for m in results:
            if (m.backend, m.stage, m.variant, m.resolution) == (backend, stage, variant, n):
                return m
        return None

    longest = f"{max(ITERATION_COUNTS)} it"
    ratios = {}
    parts = []
    for n in resolutions:
        cpu, gpu = pick("cpu", "propagate", longest, n), pick("gpu", "propagate", longest, n)
        cpu_step, gpu_step = pick("cpu", "step", "steady", n), pick("gpu", "step", "steady", n)
        if cpu is None or gpu is None:
            continue
        ratio = cpu.median_s / gpu.median_s
        step_ratio = cpu_step.median_s / gpu_step.median_s if cpu_step and gpu_step else None
        ratios[str(n)] = {"propagate": ratio, "step": step_ratio, "estimated": cpu.estimated or gpu.estimated}
        marker = "*" if cpu.estimated or gpu.estimated else ""
        step_text = f" (per step {step_ratio:.2f}x)" if step_ratio else ""
        parts.append(f"{n}^3 {ratio:.2f}x{marker}{step_text}")
    if parts:
        print(f"\ncpu/gpu cost ratio of propagation ({longest}, median time cpu / gpu): " + ", ".join(parts))
    return ratios


# --- scaling: one whole bake per point, in a fresh subprocess ---------------------------------

SCALING_ITERATIONS = 8
SCALING_REPEATS = 3
SCALING_RSM = 512  # the RSM side of the grid and triangle axes
SCALING_GRID = 32  # the grid of the RSM and triangle axes
SCALING_GRIDS = (16, 32, 64, 128, 256)
SCALING_RSM_SIZES = (256, 512, 1024, 2048, 4096)
SCALING_TRIANGLES = (1_000, 10_000, 100_000, 1_000_000, 10_000_000)
# --quick: tiny sizes, two points per axis (a slope still comes out), 2 iterations, one run each.
QUICK_SCALING = {"grids": (8, 16), "rsm_sizes": (64, 128), "triangles": (1_000, 4_000), "grid": 8, "rsm": 64, "iterations": 2}
GPU_ONLY_GRID = 256  # the largest grid runs on the GPU backend only ...
GPU_ONLY_GRID_LIMIT_BYTES = 8 * 2**30  # ... and only if its memory estimate fits in 8 GiB
FIT_POINTS = 3  # growth exponents are fitted over this many of the largest points
SCALING_STAGES = ("rsm", "inject", "occlusion", "propagate", "total")
POINT_PREFIX = "SCALING_POINT "  # the line a point's subprocess reports its result on
AXES = {  # axis -> (what the size counts, the size's unit in the fit)
    "grid": ("grid cells", "cells"),
    "rsm": ("RSM texels", "texels"),
    "triangles": ("triangles", "triangles"),
}
HEIGHTFIELD_ALBEDO = (0.6, 0.6, 0.6)


def heightfield_scene(triangle_count: int) -> tuple[SceneData, tuple]:
    """A rolling heightfield of about `triangle_count` triangles (nx x ny quads, two triangles
    each) spanning the room's floor, 0.6 to 1.4 m high; bounds = the room's cube. Built straight
    into one float32 array: 10 million triangles are 360 MB, plus as much again while building."""
    s = ROOM_SIDE
    nx = max(1, round(math.sqrt(triangle_count / 2.0)))
    ny = max(1, round(triangle_count / (2.0 * nx)))
    x = np.linspace(0.05 * s, 0.95 * s, nx + 1, dtype=np.float32)
    y = np.linspace(0.05 * s, 0.95 * s, ny + 1, dtype=np.float32)
    points = np.empty((ny + 1, nx + 1, 3), dtype=np.float32)
    points[..., 0] = x[None, :]
    points[..., 1] = y[:, None]
    points[..., 2] = 1.0 + 0.4 * np.sin(3.0 * np.pi * x / s)[None, :] * np.cos(2.0 * np.pi * y / s)[:, None]
    triangles = np.empty((2, ny, nx, 3, 3), dtype=np.float32)
    p00, p10, p01, p11 = points[:-1, :-1], points[:-1, 1:], points[1:, :-1], points[1:, 1:]
    for corner, (a, b, c) in enumerate(((p00, p10, p11), (p00, p11, p01))):
        triangles[corner, :, :, 0], triangles[corner, :, :, 1], triangles[corner, :, :, 2] = a, b, c
    sun = Sun(direction=SUN_DIRECTION, irradiance=SUN_IRRADIANCE)
    scene = SceneData(triangles.reshape(-1, 3, 3), np.asarray(HEIGHTFIELD_ALBEDO, dtype=np.float32), sun=sun)
    return scene, ((0.0, 0.0, 0.0), (s, s, s))


def point_scene(spec: dict) -> tuple[SceneData, tuple]:
    return heightfield_scene(spec["triangles"]) if spec["axis"] == "triangles" else bench_scene()


def peak_rss_since_reset() -> Optional[int]:
    """VmHWM, the resident set's high-water mark (reset by reset_peak_rss), in bytes."""
    return _status_bytes("VmHWM")


def timed_bake(backend, scene: SceneData, grid: Grid, rsm_size: int, iterations: int, sync) -> dict:
    """One bake as bake.py strings the stages together (same order, same releases), with the GPU
    finished at every stage boundary so that each stage's time is its own: seconds per stage."""
    seconds = {}
    live = []
    try:
        sync()
        start = time.perf_counter()
        rsm_map = run_rsm(backend, scene, grid, rsm_size)
        live.append(rsm_map)
        sync()
        seconds["rsm"] = time.perf_counter() - start
        start = time.perf_counter()
        injected, _ = backend.inject([rsm_map], grid)
        live.append(injected)
        backend.release(rsm_map)
        sync()
        seconds["inject"] = time.perf_counter() - start
        start = time.perf_counter()
        transmittance = run_geometry(backend, scene, grid)
        live.append(transmittance)
        sync()
        seconds["occlusion"] = time.perf_counter() - start
        start = time.perf_counter()
        backend.propagate(injected, transmittance, grid, iterations, REEMISSION, lambda k, n: None)
        sync()
        seconds["propagate"] = time.perf_counter() - start
    finally:
        backend.release(*live)
    seconds["total"] = sum(seconds[s] for s in SCALING_STAGES[:-1])
    return seconds


def scaling_point(spec: dict) -> dict:
    """Run in the point's own subprocess: build the scene, make the backend, bake once untimed at a
    tiny size (shader compilation, first-touch costs), then bake the point up to spec['repeats']
    times (fewer once the next would take the point past spec['budget_s']). Peak memory of each
    run = VmHWM after it minus VmRSS before it, the high-water mark reset just before the run."""
    if spec["backend"] == "gpu":
        gpu, failure = get_gpu()
        if gpu is None:
            return {"skipped": f"no OpenGL 4.3 context: {failure}"}
        backend = GpuBackend(gpu)
        sync = gpu.ctx.finish
    else:
        backend, sync = CpuBackend(), (lambda: None)
    scene, bounds = point_scene(spec)
    estimate = estimate_bytes(spec, scene, bounds)
    reason = skip_reason(spec, estimate)
    if reason:
        return {"skipped": reason, "estimate_bytes": estimate}
    room, room_bounds = bench_scene()
    timed_bake(backend, room, make_grid(*room_bounds, 8), 64, 2, sync)
    grid = make_grid(*bounds, spec["resolution"])
    runs = []
    while len(runs) < spec["repeats"]:
        totals = [r["seconds"]["total"] for r in runs]
        if runs and sum(totals) + statistics.median(totals) > spec["budget_s"]:
            break
        before = current_rss()
        peak_was_reset = reset_peak_rss()
        seconds = timed_bake(backend, scene, grid, spec["rsm_size"], spec["iterations"], sync)
        peak = peak_rss_since_reset()
        # The reset sets the high-water mark to the resident set at that moment, so the true growth
        # is >= 0; pages freed between the two reads can make the difference a few pages negative.
        growth = max(0, peak - before) if peak_was_reset and peak is not None and before is not None else None
        runs.append({"seconds": seconds, "peak_rss_growth_bytes": growth})
    return {
        "device": backend.device,
        "estimate_bytes": estimate,
        "triangles": int(len(scene.triangles)),
        "cells": grid.cell_count,
        "dims": list(grid.dims),
        "runs": runs,
    }


def scaling_plan(args) -> list[dict]:
    """Every point of every axis and backend, in order: dicts of the point's settings."""
    if args.quick:
        q = QUICK_SCALING
        grids, rsm_sizes, triangles = args.grids or q["grids"], q["rsm_sizes"], q["triangles"]
        fixed_grid, fixed_rsm, iterations = q["grid"], q["rsm"], q["iterations"]
    else:
        grids, rsm_sizes, triangles = args.grids or SCALING_GRIDS, SCALING_RSM_SIZES, SCALING_TRIANGLES
        fixed_grid, fixed_rsm, iterations = SCALING_GRID, SCALING_RSM, SCALING_ITERATIONS
    room_triangles = int(len(bench_scene()[0].triangles))
    points = []
    for axis, sizes in (("grid", grids), ("rsm", rsm_sizes), ("triangles", triangles)):
        for backend in args.backends:
            for size in sizes:
                point = {"axis": axis, "backend": backend, "iterations": iterations, "repeats": args.repeats,
                         "budget_s": args.stage_budget, "resolution": fixed_grid, "rsm_size": fixed_rsm,
                         "triangles": room_triangles}
                point[{"grid": "resolution", "rsm": "rsm_size", "triangles": "triangles"}[axis]] = int(size)
                point["size_label"] = {"grid": f"{size}^3", "rsm": f"{size}^2", "triangles": f"{size:.0e}".replace("+0", "")}[axis]
                points.append(point)
    return points


def estimate_bytes(spec: dict, scene: SceneData, bounds) -> int:
    """memory.estimate_bake_bytes' peak for the point: what the bake would be checked against."""
    settings = Settings(resolution=spec["resolution"], bounds=bounds, iterations=spec["iterations"], rsm_size=spec["rsm_size"])
    return memory.estimate_bake_bytes(make_grid(*bounds, spec["resolution"]), settings, scene, spec["backend"])["peak"]


def skip_reason(spec: dict, estimate: int) -> Optional[str]:
    """Why a point is not run, or None. The largest grid runs on the GPU backend only, and only
    if its estimate fits in GPU_ONLY_GRID_LIMIT_BYTES; no point runs whose estimate is over 80% of
    the memory available now."""
    if spec["axis"] == "grid" and spec["resolution"] >= GPU_ONLY_GRID:
        if spec["backend"] == "cpu":
            return (f"numpy skipped at {spec['resolution']}^3: this grid runs on gpu only (numpy's 128^3 step already "
                    f"costs ~9 s and this grid has 8x the cells: ~10 min per bake; estimate {estimate / 1e9:.1f} GB)")
        if estimate > GPU_ONLY_GRID_LIMIT_BYTES:
            return f"skipped: memory estimate {estimate / 2**30:.1f} GiB is over the {GPU_ONLY_GRID_LIMIT_BYTES / 2**30:.0f} GiB limit"
    available = memory.available_memory_bytes()
    if available is not None and estimate > 0.8 * available:
        return f"skipped: memory estimate {estimate / 1e9:.1f} GB is over 80% of the available {available / 1e9:.1f} GB"
    return None


def run_point(spec: dict) -> dict:
    """The point in a fresh `python -m tools.bench.engine --scaling-point SPEC` process."""
    root = Path(__file__).resolve().parents[2]  # run from the repository root, as this process is
    cmd = [sys.executable, "-m", "tools.bench.engine", "--scaling-point", json.dumps(spec)]
    done = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
    lines = [line for line in done.stdout.splitlines() if line.startswith(POINT_PREFIX)]
    if done.returncode != 0 or not lines:
        tail = " | ".join((done.stderr or done.stdout).strip().splitlines()[-3:])
        return {"failed": f"exit {done.returncode}: {tail}"}
    return json.loads(lines[-1][len(POINT_PREFIX):])


def summarise_point(spec: dict, result: dict) -> dict:
    point = {key: spec[key] for key in ("axis", "backend", "size_label", "resolution", "rsm_size", "iterations")}
    point["estimate_bytes"] = result.get("estimate_bytes")
    for key in ("skipped", "failed"):
        if key in result:
            point[key] = result[key]
            return point
    runs = result["runs"]
    point["triangles"] = result["triangles"]
    point["cells"] = result["cells"]
    point["dims"] = result["dims"]
    point["device"] = result["device"]
    point["size"] = {"grid": result["cells"], "rsm": spec["rsm_size"] ** 2, "triangles": result["triangles"]}[spec["axis"]]
    point["runs"] = len(runs)
    point["samples_s"] = {stage: [r["seconds"][stage] for r in runs] for stage in SCALING_STAGES}
    point["median_s"] = {stage: statistics.median(v) for stage, v in point["samples_s"].items()}
    growth = [r["peak_rss_growth_bytes"] for r in runs if r["peak_rss_growth_bytes"] is not None]
    point["peak_rss_growth_bytes"] = max(growth) if growth else None
    return point


def _mb(value: Optional[int]) -> str:
    return "?" if value is None else f"{value / MB:.0f}"


def point_line(point: dict) -> str:
    head = f"{point['axis']:<9} {point['size_label']:>7} {point['backend']:<4}"
    if "skipped" in point or "failed" in point:
        return f"{head} {point.get('skipped') or 'FAILED ' + point['failed']}"
    m = point["median_s"]
    stages = "  ".join(f"{stage} {m[stage]:.3g}" for stage in SCALING_STAGES[:-1])
    return (f"{head} {stages}  total {m['total']:.3g} s  ({point['runs']} run{'s' if point['runs'] != 1 else ''}, "
            f"{point['triangles']:,} triangles, {point['cells']:,} cells)  peak RSS +{_mb(point['peak_rss_growth_bytes'])} MB "
            f"(estimate {_mb(point['estimate_bytes'])} MB)")


def growth_exponent(sizes, values) -> Optional[float]:
    """Slope of log(value) against log(size) (least squares) over the largest FIT_POINTS points."""
    pairs = sorted((s, v) for s, v in zip(sizes, values) if v is not None and v > 0 and s > 0)[-FIT_POINTS:]
    if len(pairs) < 2 or len({s for s, _ in pairs}) < 2:
        return None
    logs = np.log(np.asarray(pairs, dtype=np.float64))
    return float(np.polyfit(logs[:, 0], logs[:, 1], 1)[0])


def print_scaling_tables(points: list[dict], backends) -> dict:
    exponents = {}
    headers = ("size", "backend", "runs") + tuple(f"{s} s" for s in SCALING_STAGES) + ("peak RSS MB", "estimate MB")
    widths = (9, 8, 5, 11, 11, 12, 13, 11, 13, 11)
    row = lambda values: "".join(str(v).ljust(w) for v, w in zip(values, widths)).rstrip()
    for axis, (counted, unit) in AXES.items():
        on_axis = [p for p in points if p["axis"] == axis]
        if not on_axis:
            continue
        first = on_axis[0]
        fixed = {"grid": f"room scene, {first.get('iterations')} iterations, RSM {first['rsm_size']}^2",
                 "rsm": f"room scene, grid {first['resolution']}^3, {first['iterations']} iterations",
                 "triangles": f"heightfield, grid {first['resolution']}^3, {first['iterations']} iterations, RSM {first['rsm_size']}^2"}[axis]
        print(f"\nscaling along {counted} ({fixed}); median seconds per stage:")
        print(row(headers))
        print(row(["-" * (w - 1) for w in widths]))
        for p in on_axis:
            if "median_s" not in p:
                print(row([p["size_label"], p["backend"], "-", p.get("skipped") or "FAILED"]))
                continue
            print(row([p["size_label"], p["backend"], p["runs"]] + [f"{p['median_s'][s]:.3g}" for s in SCALING_STAGES]
                      + [_mb(p["peak_rss_growth_bytes"]), _mb(p["estimate_bytes"])]))
        exponents[axis] = {}
        for backend in backends:
            measured = [p for p in on_axis if p["backend"] == backend and "median_s" in p]
            if not measured:
                continue
            sizes = [p["size"] for p in measured]
            fit = {stage: growth_exponent(sizes, [p["median_s"][stage] for p in measured]) for stage in SCALING_STAGES}
            fit["peak_rss"] = growth_exponent(sizes, [p["peak_rss_growth_bytes"] for p in measured])
            fit["fitted_over"] = [p["size_label"] for p in sorted(measured, key=lambda p: p["size"])[-FIT_POINTS:]]
            exponents[axis][backend] = fit
            text = ", ".join(f"{k} {v:.2f}" if v is not None else f"{k} -" for k, v in fit.items() if k != "fitted_over")
            print(f"growth exponent vs {unit}, {backend} (slope of log t vs log {unit} over {', '.join(fit['fitted_over'])}): {text}")
    return exponents


def run_scaling(args) -> int:
    started = time.perf_counter()
    renderer = "not queried (gpu backend not selected)"
    if "gpu" in args.backends:
        gpu, failure = get_gpu()
        renderer = gpu.renderer if gpu is not None else f"unavailable ({failure})"
    info = {"cpu": f"{cpu_model()} ({os.cpu_count()} logical cores)", "load_average_at_start": load_average(),
            "gl_renderer": renderer, "python": platform.python_version(), "numpy": np.__version__,
            "repeats": args.repeats, "stage_budget_s": args.stage_budget, "occlusion": OCCLUSION, "reemission": REEMISSION,
            "memory": "peak RSS growth per point: VmHWM after the bake - VmRSS before it, fresh subprocess, high-water mark reset "
                      "before each run (llvmpipe's GPU buffers are process memory and count); estimate = memory.estimate_bake_bytes peak"}
    print("LPV engine scaling benchmark (python -m tools.bench.engine --scaling)")
    print(f"CPU: {info['cpu']}; python {info['python']}, numpy {info['numpy']}; GL renderer: {renderer}")
    print(f"load average at start: {info['load_average_at_start']}")
    print("each point: a fresh subprocess, one untimed warm-up bake (8^3, RSM 64^2), then up to "
          f"{args.repeats} whole bakes (fewer once the next would pass {args.stage_budget:g} s); median seconds per stage, "
          "GPU finished at every stage boundary; occlusion on, " + f"{REEMISSION} re-emission")
    print(f"memory: {info['memory']}")
    points = []
    room, room_bounds = bench_scene()
    for spec in scaling_plan(args):
        # The grid axis's rules are checked here too, so a skipped point costs no subprocess.
        reason = skip_reason(spec, estimate_bytes(spec, room, room_bounds)) if spec["axis"] == "grid" else None
        result = {"skipped": reason, "estimate_bytes": estimate_bytes(spec, room, room_bounds)} if reason else run_point(spec)
        point = summarise_point(spec, result)
        points.append(point)
        print(point_line(point), flush=True)
    exponents = print_scaling_tables(points, args.backends)
    wall = time.perf_counter() - started
    print(f"\nscaling benchmark wall time: {wall:.0f} s; load average at the end: {load_average()}")
    if args.json:
        report = {"info": info, "points": points, "exponents": exponents, "wall_s": wall, "load_average_at_end": load_average()}
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=2)
        print(f"numbers written to {args.json}")
    return 0


def town_scene(side: float = 200.0, towers: int = 60, seed: int = 1) -> SceneData:
    """A ground of `side` metres with `towers` boxes 4-12 m wide and 5-100 m tall: an extent far
    larger than a 0.1 m cell, in every axis."""
    rng = np.random.default_rng(seed)
    parts = [subdivided_quad((-side / 2, -side / 2, 0.0), (side, 0.0, 0.0), (0.0, side, 0.0), 8)]
    for _ in range(towers):
        width = rng.uniform(4.0, 12.0, 2)
        corner = rng.uniform(-side / 2 + 12.0, side / 2 - 12.0, 2)
        parts += box_without_bottom((corner[0], corner[1], 0.0), (width[0], width[1], rng.uniform(5.0, 100.0)), 1)
    tris = np.concatenate(parts).astype(np.float32)
    return SceneData(tris, np.asarray(HEIGHTFIELD_ALBEDO, dtype=np.float32), Sun(direction=SUN_DIRECTION, irradiance=SUN_IRRADIANCE))


def run_cascades(args) -> int:
    """--cascades: one cascaded bake per backend (cascade_layout.cascade_grids: as many levels as the town
    needs at a 0.1 m finest cell), each in this process with its peak resident set reset before."""
    from addon.engine.bake import bake
    from addon.engine.settings import Settings

    cells = args.cascade_cells
    scene = town_scene()
    for name in args.backends:
        settings = Settings(resolution=cells, cell_size=0.1, cascades="auto", iterations=8, rsm_size="auto",
                            occlusion=True, backend=name)
        before = current_rss()
        reset = reset_peak_rss()
        start = time.perf_counter()
        volume = bake(scene, settings)
        wall = time.perf_counter() - start
        peak = peak_rss_since_reset() if reset else peak_rss()
        stats = volume.stats
        print(f"cascades, {name}: {len(volume.levels)} levels of up to {cells}^3 cells "
              f"({stats['cells'] / 1e6:.2f} M cells), {len(scene.triangles)} triangles, {wall:.1f} s; "
              f"peak resident set {_mb(peak)} MB (growth {_mb(peak - before if peak and before else None)} MB), "
              f"estimate {_mb(stats['memory_estimate_bytes'])} MB", flush=True)
        for k, level in enumerate(stats["levels"]):
            g = level["grid"]
            print(f"  level {k}: {'x'.join(map(str, g['dims']))} cells of {g['cell_size']:.3g} m, "
                  f"{level['seconds']['total']:.1f} s, RSM {level['rsm_size']}^2, estimate {_mb(level['memory_estimate_bytes'])} MB", flush=True)
    return 0


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tools.bench.engine", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"grids {list(QUICK_GRIDS)}, {QUICK_REPEATS} repeats (a smoke run)")
    parser.add_argument("--backends", default="cpu,gpu", help="comma-separated: cpu, gpu (default cpu,gpu)")
    parser.add_argument("--grids", default=None, help=f"comma-separated cells per side (default {','.join(map(str, DEFAULT_GRIDS))})")
    parser.add_argument("--repeats", type=int, default=None, help=f"runs per figure, the median is reported (default {DEFAULT_REPEATS})")
    parser.add_argument("--stage-budget", type=float, default=DEFAULT_STAGE_BUDGET_S,
                        help=f"seconds one measurement may take before it stops adding runs (default {DEFAULT_STAGE_BUDGET_S:g})")
    parser.add_argument("--json", metavar="PATH", help="also write every number to PATH as JSON")
    parser.add_argument("--scaling", action="store_true",
                        help="whole bakes along grid size, RSM size and triangle count, one subprocess per point, with "
                             f"growth exponents (default {SCALING_REPEATS} repeats; --grids replaces the grid axis)")
    parser.add_argument("--scaling-point", metavar="SPEC", help=argparse.SUPPRESS)  # one point, in its subprocess
    parser.add_argument("--cascades", action="store_true",
                        help="one cascaded bake of a 200 m town (levels of --cascade-cells cells, 0.1 m finest cell, "
                             "8 iterations) per backend: levels, seconds and peak memory against the estimate")
    parser.add_argument("--cascade-cells", type=int, default=128, help="cells per cascade level and axis (default 128)")
    args = parser.parse_args(argv)
    args.backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = set(args.backends) - {"cpu", "gpu"}
    if unknown:
        parser.error(f"unknown backend(s): {', '.join(sorted(unknown))}")
    if args.grids is not None:
        args.grids = [int(g) for g in args.grids.split(",") if g.strip()]
    elif not args.scaling:
        args.grids = list(QUICK_GRIDS if args.quick else DEFAULT_GRIDS)
    if args.repeats is None:
        args.repeats = 1 if args.quick and args.scaling else QUICK_REPEATS if args.quick else SCALING_REPEATS if args.scaling else DEFAULT_REPEATS
    if args.repeats < 1 or any(g < 2 for g in args.grids or ()):
        parser.error("--repeats must be >= 1 and every grid >= 2 cells per side")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.scaling_point:
        print(POINT_PREFIX + json.dumps(scaling_point(json.loads(args.scaling_point))), flush=True)
        return 0
    if args.scaling:
        return run_scaling(args)
    if args.cascades:
        return run_cascades(args)
    started = time.perf_counter()
    scene, bounds = bench_scene()
    backends = []
    renderer = "not queried (gpu backend not selected)"
    skipped_gpu = None
    for name in args.backends:
        if name == "cpu":
            backends.append(CpuBackend())
            continue
        gpu, failure = get_gpu()
        if gpu is None:
            skipped_gpu = f"gpu backend skipped: {failure}"
            renderer = "unavailable"
            continue
        backends.append(GpuBackend(gpu))
        renderer = gpu.renderer
    info = print_header(args, scene, renderer)
    if skipped_gpu:
        print(skipped_gpu)
    report = {"info": info, "gpu_skipped": skipped_gpu, "backends": {}}
    results: list[Measurement] = []
    for backend in backends:
        print(f"\n== backend {backend.name}: {backend.device} ==", flush=True)
        rss_before = current_rss()
        peak_was_reset = reset_peak_rss()
        backend_started = time.perf_counter()
        measurements = BackendBench(backend, scene, bounds, args.repeats, args.stage_budget).run(args.grids)
        results += measurements
        print(f"({backend.name} backend: {time.perf_counter() - backend_started:.0f} s)")
        memory = print_memory(backend, args.grids, bounds, peak_was_reset, rss_before)
        report["backends"][backend.name] = {"device": backend.device, "measurements": [m.to_json() for m in measurements],
                                            "memory": memory}
    report["cpu_over_gpu_propagation"] = print_ratios(results, args.grids)
    finish_report(report, started, args.json)
    return 0


def finish_report(report: dict, started: float, json_path) -> None:
    """The closing lines every benchmark prints (wall time, load), and the JSON file if asked."""
    report["wall_s"] = time.perf_counter() - started
    report["load_average_at_end"] = load_average()
    print(f"\nbenchmark wall time: {report['wall_s']:.0f} s; load average at the end: {report['load_average_at_end']}")
    if json_path:
        with open(json_path, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=2)
        print(f"numbers written to {json_path}")


if __name__ == "__main__":
    sys.exit(main())

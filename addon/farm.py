"""Farm bakes on Dask distributed: `python -m addon bake shot.blend --frames 1-240 --workers 4` (a
local cluster of worker processes) or `--scheduler tcp://host:8786` (a running cluster, whose
workers were started with `dask worker tcp://host:8786` in the same environment, with the .blend
and the output folder on storage every node reaches at the same path).

The client (cli.bake_command) opens the .blend, plans the sequence's grid once and writes the plan
(cli.write_plan) into the output folder. bake_on_cluster then splits the frames into chunks and
submits one task per chunk; a task (bake_chunk) runs `python -m addon bake FILE --frames A-B
--plan PLAN` in a child process on its worker, so Blender runs in a process of its own (the bpy
module is not meant to run in a worker's task threads, and a crash takes only the child down):

- a chunk whose child exits 1 failed for a reason that a retry will not change (a .blend the
  worker cannot open, a scene without a sun): its one-line error is the chunk's result;
- a child that crashed (a signal, an unexpected exit) raises ChunkCrashed, which Dask retries
  (RETRIES) on any worker; a worker process that dies has its tasks rescheduled by the scheduler
  on the others (its allowed-failures rule);
- frames are idempotent: a chunk's bake skips frames whose files carry their key
  (blender.frames: files-only runs), so a re-run, or a retried chunk, redoes only what is missing.

The client prints each chunk's frame lines as the chunk ends, then a progress line (frames done of
total, rate, time left), and one summary line; FarmResult.ok is False when any frame failed after
the retries (the command then exits 1). The dashboard's address is printed when the cluster has
one (a local cluster has one only where bokeh is installed).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

RETRIES = 2  # a crashed chunk runs up to three times
MAX_CHUNK = 10  # frames per task at most: a lost worker costs at most this many frames' work
TASKS_PER_WORKER = 4  # enough tasks that a slow or lost worker does not hold the end of the run
WORKER_WAIT_SECONDS = 120  # a running scheduler with no worker: stop instead of waiting for ever
CRASH_HOOK = "LPV_FARM_CRASH_ONCE"  # tests: "FRAME:MARKER" kills the worker process taking FRAME's chunk, once


class FarmError(Exception):
    pass


class ChunkCrashed(RuntimeError):
    """The chunk's child process died without a message of its own: worth a retry elsewhere."""


@dataclass
class ChunkResult:
    start: int
    end: int
    ok: bool
    lines: list = field(default_factory=list)  # the child's stdout lines: one per frame, then its summary
    error: str = ""
    worker: str = ""
    seconds: float = 0.0


@dataclass
class FarmResult:
    ok: bool
    summary: str
    chunks: list
    seconds: float


def chunks_of(frames: list[int], workers: int, chunk: Optional[int] = None) -> list[tuple[int, int]]:
    """Consecutive frame ranges (first, last), `chunk` frames each (default: about TASKS_PER_WORKER
    tasks per worker, at most MAX_CHUNK frames): consecutive frames of one chunk reuse each other's
    work (a moving sun keeps the geometry stages)."""
    if chunk is None:
        chunk = max(1, min(MAX_CHUNK, math.ceil(len(frames) / (TASKS_PER_WORKER * max(1, workers)))))
    out = []
    for i in range(0, len(frames), chunk):
        part = frames[i:i + chunk]
        out.append((part[0], part[-1]))
    return out


def _package_root() -> str:
    """The folder that holds this package on the machine running the task (workers import it from
    their own environment)."""
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _crash_if_asked(start: int, end: int) -> None:
    hook = os.environ.get(CRASH_HOOK)
    if not hook:
        return
    frame, _, marker = hook.partition(":")
    if start <= int(frame) <= end and not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write(f"worker process {os.getpid()} killed while taking frames {start}-{end}\n")
        os._exit(1)  # the worker process itself dies, as a lost node would


def bake_chunk(blend: str, scene: str, start: int, end: int, output: str, plan: str) -> ChunkResult:
    """One chunk on a worker: the frames start..end baked by a child `python -m addon bake`."""
    _crash_if_asked(start, end)
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        worker = "local"
    started = time.perf_counter()
    command = [sys.executable, "-m", "addon", "bake", blend, "--scene", scene, "--frames", f"{start}-{end}",
               "--output", output, "--plan", plan, "--max-frames", str(end - start + 1)]
    environment = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [_package_root(), os.environ.get("PYTHONPATH")])))
    environment.pop(CRASH_HOOK, None)
    child = subprocess.run(command, capture_output=True, text=True, env=environment, cwd=_package_root())
    seconds = time.perf_counter() - started
    lines = [line for line in child.stdout.splitlines() if line.startswith("frame ")]
    if child.returncode == 0:
        return ChunkResult(start, end, True, lines, "", worker, seconds)
    errors = [line for line in child.stderr.splitlines() if line.startswith("error: ")]
    if child.returncode == 1 and errors:  # the child's own one-line error: a retry would say it again
        return ChunkResult(start, end, False, lines, errors[-1][len("error: "):], worker, seconds)
    tail = " ".join(child.stderr.split()[-30:])
    raise ChunkCrashed(f"frames {start}-{end}: the bake process exited with status {child.returncode} on {worker} ({tail})")


def _client(workers: Optional[int], scheduler: Optional[str]):
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask is in requirements.txt
        raise FarmError(f"--workers/--scheduler need the dask and distributed packages ({exc})") from None
    if scheduler:
        try:
            return Client(scheduler, timeout="30s"), None
        except (OSError, TimeoutError) as exc:
            raise FarmError(f"cannot reach the Dask scheduler {scheduler}: {' '.join(str(exc).split())}") from None
    dashboard = ":0" if _has_bokeh() else None
    # One task per worker process at a time: each bake uses every core its engine is given.
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=dashboard,
                           silence_logs=40)
    return Client(cluster), cluster


def _add_on_found() -> Optional[str]:
    """On a worker: where the add-on is, or None when the worker's Python cannot import it."""
    import importlib.util

    spec = importlib.util.find_spec("addon")
    return os.path.dirname(spec.origin) if spec is not None and spec.origin else None


def _check_workers(client) -> None:
    """Every worker must import this package (the tasks are its functions): a worker started
    outside this environment fails the run at once, in one line, instead of every task later."""
    try:
        found = client.run(_add_on_found)
    except Exception as exc:  # a worker that cannot even unpickle this module's function
        raise FarmError(f"the Dask workers cannot run the add-on's tasks ({' '.join(str(exc).split())[:200]}); start them "
                        f"from this environment: {sys.executable.rsplit('/python', 1)[0]}/dask worker SCHEDULER") from None
    missing = sorted(address for address, where in found.items() if where is None)
    if missing:
        raise FarmError(f"workers {', '.join(missing)} cannot import the add-on; start them from this environment "
                        f"(run tools/setup.sh there, or set PYTHONPATH={_package_root()})")


def _has_bokeh() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None  # the dashboard's own dependency


def dashboard_link(client, cluster) -> Optional[str]:
    """The dashboard's address, where there is a dashboard: a local cluster has one only with
    bokeh (_client); a remote scheduler says so in its services."""
    if cluster is not None and not _has_bokeh():
        return None  # distributed lists a dashboard service that serves nothing without bokeh
    try:
        if "dashboard" not in client.scheduler_info().get("services", {}):
            return None
        return client.dashboard_link
    except (KeyError, AttributeError, ValueError):
        return None


def _renumbered(line: str, positions: dict[int, int], total: int) -> str:
    """A chunk's "frame 12 (2/3): ..." line with the frame's place in the whole run."""
    head, _, rest = line.partition(": ")
    parts = head.split()
    if len(parts) >= 2 and parts[0] == "frame" and parts[1].isdigit() and int(parts[1]) in positions:
        return f"frame {parts[1]} ({positions[int(parts[1])]}/{total}): {rest}"
    return line


def bake_on_cluster(blend: str, scene: str, frames: list[int], output: str, plan: str, workers: Optional[int] = None,
                    scheduler: Optional[str] = None, chunk: Optional[int] = None, out=sys.stdout) -> FarmResult:
    """Bake `frames` on the cluster (module docstring); prints progress to `out`."""
    from distributed import as_completed

    started = time.perf_counter()
    client, cluster = _client(workers, scheduler)
    try:
        if cluster is None:
            try:
                client.wait_for_workers(1, timeout=WORKER_WAIT_SECONDS)
            except TimeoutError:
                raise FarmError(f"no Dask worker joined {scheduler} within {WORKER_WAIT_SECONDS} s "
                                f"(start them with: dask worker {scheduler})") from None
        _check_workers(client)
        count = len(client.scheduler_info().get("workers", {})) or (workers or 1)
        ranges = chunks_of(frames, count, chunk)
        where = f"a local cluster of {count} worker processes" if cluster is not None else f"{scheduler} ({count} workers)"
        print(f"farm: {len(frames)} frames in {len(ranges)} chunks on {where}", file=out, flush=True)
        link = dashboard_link(client, cluster)
        if link:
            print(f"farm: dashboard {link}", file=out, flush=True)
        futures = {client.submit(bake_chunk, blend, scene, a, b, output, plan, pure=False, retries=RETRIES,
                                 key=f"lpv-frames-{a}-{b}-{time.time_ns()}"): (a, b) for a, b in ranges}
        results, done = [], 0
        positions = {frame: i + 1 for i, frame in enumerate(frames)}
        for future in as_completed(futures):
            a, b = futures[future]
            try:
                result = future.result()
            except Exception as exc:  # crashed after its retries, or its workers kept dying (KilledWorker)
                result = ChunkResult(a, b, False, [], " ".join(str(exc).split())[:300] or type(exc).__name__)
            results.append(result)
            for line in result.lines:
                print(_renumbered(line, positions, len(frames)), file=out, flush=True)
            done += b - a + 1
            elapsed = time.perf_counter() - started
            rate = done / elapsed * 60.0
            left = (len(frames) - done) * elapsed / done
            state = "" if result.ok else f" (frames {a}-{b} failed: {result.error})"
            print(f"farm: {done}/{len(frames)} frames, {rate:.1f} frames/min, about {left:.0f} s left{state}",
                  file=out, flush=True)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    seconds = time.perf_counter() - started
    failed = sorted((r for r in results if not r.ok), key=lambda r: r.start)
    frames_failed = sum(r.end - r.start + 1 for r in failed)
    if failed:
        first = failed[0]
        summary = (f"{frames_failed} of {len(frames)} frames failed after retries "
                   f"(frames {', '.join(f'{r.start}-{r.end}' for r in failed)}; frames {first.start}-{first.end}: {first.error})")
    else:
        rate = len(frames) / seconds * 60.0
        summary = f"{len(frames)} frames baked on {count} workers in {seconds:.1f} s ({rate:.1f} frames/min); files in {output}"
    print(f"farm: {summary}", file=out, flush=True)
    return FarmResult(not failed, summary, sorted(results, key=lambda r: r.start), seconds)

"""One bake, the same for the button, the scripting API and headless runs:

    prepare()    on the main thread: read the evaluated scene (extract.py) and the settings
    run_engine() anywhere: the engine bake, on one persistent worker thread (its GPU context
                 stays current there), with progress and cancellation
    finish()     on the main thread: write the volume back into Blender (writeback.py) and keep
                 the report in scene.lpv.last_report

The engine keeps its stage results (shadow maps and injection, geometry volume, finished volume) in
a StageCache in the `cache` folder inside the output folder (writeback.output_directory), so a bake
whose inputs did not change, in this session or a later one, reuses them (engine/cache.py).

Nothing here changes the user's file before finish(), and finish() is transactional, so a bake
that fails or is cancelled at any point leaves the file as it was."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import os
import time
from typing import Callable, Optional

from ..engine import LightVolume, Settings, bake
from ..engine.backends import select_backend, transport_decision, with_transport
from ..engine.cache import StageCache
from ..engine.planner import VolumeLayout
from ..engine.rays import available as rays_available
from ..engine.settings import AUTO
from . import extract, writeback
from .properties import AUTOMATIC_BOUNDS

CACHE_FOLDER = "cache"  # the engine's stage cache, inside the output folder

log = logging.getLogger(__name__)

_worker: Optional[concurrent.futures.ThreadPoolExecutor] = None


def worker() -> concurrent.futures.ThreadPoolExecutor:
    """The single engine thread. One thread, so the GPU context it creates is always current
    where it is used, and bakes never run two at a time."""
    global _worker
    if _worker is None:
        _worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="lpv-bake")
    return _worker


def shutdown_worker() -> None:
    global _worker
    if _worker is not None:
        _worker.shutdown(wait=True)
        _worker = None


@dataclasses.dataclass
class BakeJob:
    scene_name: str
    frame: int
    extraction: extract.Extraction
    settings: Settings
    cache_dir: Optional[str] = None  # the engine's StageCache folder; None: no cache
    # The grids to bake, already decided (a frame sequence's, engine.sequence); None: the engine's
    # planner decides them from the settings.
    layout: Optional[VolumeLayout] = None


def prepare(scene, depsgraph, overrides: Optional[dict] = None) -> BakeJob:
    """Read the scene; raise SceneError/ValueError with a readable message if it cannot bake.
    `overrides` replace Settings fields (the scripting API) without touching scene.lpv."""
    extraction = extract.extract(depsgraph)
    if overrides:
        unknown = set(overrides) - {f.name for f in dataclasses.fields(Settings)}
        if unknown:
            raise ValueError(f"unknown bake settings: {', '.join(sorted(unknown))}")
    lpv = scene.lpv
    bounds = None if lpv.bounds_mode in AUTOMATIC_BOUNDS else extract.volume_bounds(lpv, extraction)
    if overrides and overrides.get("bounds") is not None:
        bounds = overrides["bounds"]  # no camera needed for Limit to Camera: the box is given
    settings = lpv.to_engine_settings(bounds, depsgraph)
    if overrides:
        settings = dataclasses.replace(settings, **overrides)
    return BakeJob(scene.name, scene.frame_current, extraction, settings, cache_directory(scene))


def cache_directory(scene) -> str:
    """The engine's stage cache: the `cache` folder inside the output folder."""
    return os.path.join(writeback.output_directory(scene), CACHE_FOLDER)


def run_engine(
    job: BakeJob,
    progress: Optional[Callable[[str, float], None]] = None,
    should_cancel: Optional[Callable[[], bool]] = None,
) -> concurrent.futures.Future:
    """Start the engine bake on the worker thread; the future's result is the LightVolume. The
    engine reuses and fills the stage cache in job.cache_dir."""
    cache = StageCache(job.cache_dir) if job.cache_dir else None
    return worker().submit(bake, job.extraction.scene, job.settings, progress, should_cancel, cache, job.layout)


def backend_name(settings: Settings) -> str:
    """The backend a bake of `settings` runs on ('gpu' or 'cpu'), asked on the worker thread,
    where the engine's GPU context lives (creating it there once, for the bakes that follow):
    what plans the grid for the memory budget must size it for the backend that runs."""
    return worker().submit(lambda: select_backend(settings.backend, with_transport(settings)[0].transport)[0].name).result()


def transport_name(transport: str, backend: str = "auto") -> str:
    """The transport a bake with these settings runs ('auto' decided by the engine,
    backends.transport_decision), asked on the worker thread as backend_name is."""
    if transport != AUTO:
        return transport
    if backend != "gpu" and rays_available()[0]:  # decided without the GPU: no need to wait for the worker
        return transport_decision(transport, backend)[0]
    return worker().submit(lambda: transport_decision(transport, backend)[0]).result()


def with_decided_transport(settings: Settings) -> Settings:
    """`settings` with the transport a bake of them runs (transport_name): what plans a grid
    before the bake must plan it for that transport."""
    return dataclasses.replace(settings, transport=transport_name(settings.transport, settings.backend))


def finish(scene, job: BakeJob, volume: LightVolume, write_volume: bool = True, frame_key: Optional[str] = None,
           same_as: Optional[int] = None) -> dict:
    """Write the volume back and record the report; returns the report. write_volume=False keeps
    the OpenVDB file and Volume object as they are; frame_key, same_as: for the frame's sidecar
    and a reused frame's linked files (writeback.write_back)."""
    start = time.perf_counter()
    files = writeback.write_back(scene, volume, job.frame, job.extraction.object_names, write_volume=write_volume,
                                 frame_key=frame_key, same_as=same_as)
    # The engine's stats first: its "suns" is a count, the report's is the suns' names.
    report = {
        **volume.stats,
        "frame": job.frame,
        "objects": len(job.extraction.object_names),
        "triangles": job.extraction.triangle_count,
        "suns": job.extraction.sun_names,
        "sun_count": len(job.extraction.sun_names),
        "warnings": job.extraction.warnings,
        "write_back_seconds": time.perf_counter() - start,
        "write_back": _jsonable(files),
    }
    scene.lpv.last_report = json.dumps(report)
    log.info("LPV bake of %s frame %d: %s", scene.name, job.frame, summary_line(report))
    return report


def bake_scene(scene, depsgraph, overrides: Optional[dict] = None, progress=None, should_cancel=None) -> LightVolume:
    """The whole bake, synchronously (headless runs, the scripting API, the operator's execute)."""
    job = prepare(scene, depsgraph, overrides)
    volume = run_engine(job, progress, should_cancel).result()
    finish(scene, job, volume)
    return volume


def one_line(exc: BaseException) -> str:
    """An error as the one line the artist sees (the log keeps the traceback): input errors
    (SceneError is a ValueError) say what is wrong; anything else also names its type."""
    text = " ".join(str(exc).split())
    return text if isinstance(exc, (ValueError, writeback.OutputError)) else f"{type(exc).__name__}: {text}"


def summary_line(report: dict) -> str:
    seconds = report.get("seconds", {})
    dims = report.get("grid", {}).get("dims", [])
    head = f"{report.get('backend', '?')} backend, {'x'.join(map(str, dims))} cells, {seconds.get('total', 0.0):.2f} s"
    if report.get("transport") == "rays":
        return f"{head}, {report.get('probes', 0):,} probes x {report.get('rays_per_probe', 0)} rays"
    injected = report.get("flux", {}).get("injected", [0.0, 0.0, 0.0])
    return f"{head}, {sum(injected) / 3.0:.3g} W injected"


def _jsonable(value):
    """The write-back report may hold paths and tuples: keep what JSON can say."""
    return json.loads(json.dumps(value, default=str))

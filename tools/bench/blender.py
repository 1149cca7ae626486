"""Benchmark of the Blender side: extraction, write-back and the auto-update preview's latency.
It prints numbers and asserts nothing. Needs bpy (Blender as a module, or a Blender binary).

    python -m tools.bench.blender [--quick] [--backends gpu,cpu] [--scenes cornell_open,...] [--json PATH]

1. Extraction (extract.extract of an evaluated depsgraph) of a million triangles, built four ways:
   one mesh object (a grid written with foreach_set), the same with its triangles made by a
   Subdivision Surface modifier (what extraction reads is the evaluated mesh), 1,000 linked
   duplicates of one 1,000-triangle mesh, and 1,000 collection instances of one 1,000-triangle
   object. CPU seconds (time.process_time, every thread of the process) and wall seconds: the
   first call on a freshly evaluated depsgraph ("cold": Blender computes the loop triangles then)
   and the median of the next 3 calls ("warm": what a preview re-extraction costs when only
   the sun moved).
2. Write-back (writeback.write_back) of a smooth synthetic 'visible' LightVolume (the 'rays'
   transport's kind: SH9 probes, a probe mask, planes) at 32^3, 64^3 and 128^3 into an empty scene
   with a few objects and materials, split into its parts by wrapping writeback's module functions
   while it runs (the module is not changed): the probes and planes images, EXR writes, VDB write,
   image loads, node group, Volume datablock load, materials, and the rest (file renames,
   datablock swaps). Bytes written = the frame's two EXR files (probes, planes) and its VDB file.
3. Preview latency: in each sample scene (bounds = its "LPV Bounds" empty), what auto-update does
   after the sun turns (preview.py's _start_preview, the engine on the worker thread, _collect):
   the depsgraph re-evaluation, preview.scene_signature, pipeline.prepare (the extraction),
   pipeline.run_engine (the bake; the engine's own seconds per stage) and preview._write_back,
   at 32^3 and RSM 256^2 with 8 and 16 iterations on each backend, the sun rotated 3 degrees
   before every run; one untimed warm-up run, then the median of 5 runs. The
   0.25 s debounce before the bake starts is not counted.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Optional

import bpy
import numpy as np

from addon.blender import versions
from addon.engine import LightVolume
from addon.engine.gl import get_gpu
from addon.engine.grid import make_grid
from tools.bench.engine import cpu_model, finish_report, load_average

ROOT = Path(__file__).resolve().parents[2]
SAMPLE_SCENES = ("cornell_open", "window_room", "courtyard")
BOUNDS_OBJECT_NAME = "LPV Bounds"

TRIANGLES = 1_000_000
INSTANCES = 1_000  # duplicates / collection instances of one mesh of TRIANGLES // INSTANCES triangles
EXTRACT_REPEATS = 3
WRITEBACK_GRIDS = (32, 64, 128)
WRITEBACK_REPEATS = 3
WRITEBACK_OBJECTS = 6  # boxes with their own materials: the materials the write-back edits
PREVIEW = {"resolution": 32, "rsm_size": 256, "iterations": (8, 16)}
PREVIEW_REPEATS = 5
SUN_TURN_DEGREES = 3.0

QUICK = {"triangles": 10_000, "instances": 10, "writeback_grids": (8, 16), "repeats": 1,
         "preview": {"resolution": 8, "rsm_size": 64, "iterations": (2, 4)}, "preview_repeats": 2,
         "scenes": ("cornell_open",)}

MS = 1e3
MB = 1e6


# --- scene building ---------------------------------------------------------------------------


def reset_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def add_sun() -> bpy.types.Object:
    light = bpy.data.lights.new("Sun", type="SUN")
    light.energy = 3.0
    obj = bpy.data.objects.new("Sun", light)
    obj.rotation_euler = (math.radians(30.0), math.radians(10.0), 0.0)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def grey_material(name: str = "Grey", colour=(0.6, 0.6, 0.6)) -> bpy.types.Material:
    material = versions.new_material(name)
    material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (*colour, 1.0)
    return material


def grid_mesh(name: str, quads_x: int, quads_y: int, size: float = 10.0) -> bpy.types.Mesh:
    """A flat grid of quads_x * quads_y quads (2 triangles each) written with foreach_set: a
    million triangles take well under a second this way (from_pydata's Python lists take ~10)."""
    xs = np.linspace(-size / 2, size / 2, quads_x + 1, dtype=np.float32)
    ys = np.linspace(-size / 2, size / 2, quads_y + 1, dtype=np.float32)
    co = np.zeros((quads_y + 1, quads_x + 1, 3), dtype=np.float32)
    co[..., 0], co[..., 1] = xs[None, :], ys[:, None]
    corner = (np.arange(quads_y)[:, None] * (quads_x + 1) + np.arange(quads_x)[None, :]).reshape(-1)
    loops = np.stack([corner, corner + 1, corner + quads_x + 2, corner + quads_x + 1], axis=1).astype(np.int32)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(co.reshape(-1, 3)))
    mesh.vertices.foreach_set("co", co.reshape(-1))
    mesh.loops.add(loops.size)
    mesh.loops.foreach_set("vertex_index", loops.reshape(-1))
    mesh.polygons.add(len(loops))
    mesh.polygons.foreach_set("loop_start", np.arange(0, loops.size, 4, dtype=np.int32))
    mesh.update()
    return mesh


def quads_for(triangles: int) -> tuple[int, int]:
    """A grid of exactly triangles / 2 quads, about twice as wide as deep."""
    quads = max(1, triangles // 2)
    quads_y = max(1, int(math.sqrt(quads / 2.0)))
    while quads % quads_y:
        quads_y -= 1
    return quads // quads_y, quads_y


def link(obj: bpy.types.Object, collection=None) -> bpy.types.Object:
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def build_one_mesh(triangles: int, instances: int) -> dict:
    mesh = grid_mesh("Ground", *quads_for(triangles))
    mesh.materials.append(grey_material())
    link(bpy.data.objects.new("Ground", mesh))
    return {"objects": 1}


def build_subdivided_mesh(triangles: int, instances: int) -> dict:
    """A grid of a quarter of the quads with a level-1 Subdivision Surface modifier: the evaluated
    mesh the extraction reads has `triangles` triangles."""
    quads_x, quads_y = quads_for(triangles // 4)
    mesh = grid_mesh("Ground", quads_x, quads_y)
    mesh.materials.append(grey_material())
    obj = link(bpy.data.objects.new("Ground", mesh))
    modifier = obj.modifiers.new("Subdivision", "SUBSURF")
    modifier.levels = modifier.render_levels = 1
    return {"objects": 1, "modifier": "Subdivision Surface level 1"}


def _instance_positions(count: int) -> np.ndarray:
    side = math.ceil(math.sqrt(count))
    index = np.arange(count)
    return np.stack([index % side, index // side, np.zeros(count)], axis=1) * 1.2


def build_linked_duplicates(triangles: int, instances: int) -> dict:
    mesh = grid_mesh("Tile", *quads_for(triangles // instances), size=1.0)
    mesh.materials.append(grey_material())
    for i, position in enumerate(_instance_positions(instances)):
        obj = bpy.data.objects.new(f"Tile {i:04d}", mesh)
        obj.location = position
        link(obj)
    return {"objects": instances}


def build_collection_instances(triangles: int, instances: int) -> dict:
    """`instances` empties instancing one collection (excluded from the view layer, so its object
    is seen through the instances only) that holds one mesh object."""
    collection = bpy.data.collections.new("Tile Source")
    bpy.context.scene.collection.children.link(collection)
    bpy.context.view_layer.layer_collection.children[collection.name].exclude = True
    mesh = grid_mesh("Tile", *quads_for(triangles // instances), size=1.0)
    mesh.materials.append(grey_material())
    link(bpy.data.objects.new("Tile", mesh), collection)
    for i, position in enumerate(_instance_positions(instances)):
        empty = bpy.data.objects.new(f"Tile instance {i:04d}", None)
        empty.instance_type = "COLLECTION"
        empty.instance_collection = collection
        empty.location = position
        link(empty)
    return {"objects": instances, "instancing": "collection instances (empties)"}


EXTRACTION_CASES = (
    ("one mesh", build_one_mesh),
    ("one mesh, subdivision modifier", build_subdivided_mesh),
    ("linked duplicates", build_linked_duplicates),
    ("collection instances", build_collection_instances),
)


# --- timing helpers ---------------------------------------------------------------------------


def timed(run: Callable[[], object]) -> tuple[float, float, object]:
    """(CPU seconds, wall seconds, result) of one call."""
    cpu, wall = time.process_time(), time.perf_counter()
    result = run()
    return time.process_time() - cpu, time.perf_counter() - wall, result


def median(values) -> float:
    return float(statistics.median(values))


# --- 1. extraction ----------------------------------------------------------------------------


def bench_extraction(triangles: int, instances: int, repeats: int) -> list[dict]:
    from addon.blender import extract

    print(f"\n== extraction: {triangles:,} triangles, cold call + median of {repeats} warm calls ==", flush=True)
    results = []
    for name, build in EXTRACTION_CASES:
        reset_scene()
        add_sun()
        built = build(triangles, instances)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        cold_cpu, cold_wall, extraction = timed(lambda: extract.extract(depsgraph))
        warm = [timed(lambda: extract.extract(depsgraph))[:2] for _ in range(repeats)]
        result = {
            "case": name, **built, "triangles": extraction.triangle_count,
            "cold_cpu_s": cold_cpu, "cold_wall_s": cold_wall,
            "cpu_s": [c for c, _ in warm], "wall_s": [w for _, w in warm],
            "median_cpu_s": median(c for c, _ in warm), "median_wall_s": median(w for _, w in warm),
        }
        results.append(result)
        print(f"extract  {name:<32} {result['triangles']:>10,} triangles in {result['objects']:>5} object(s): "
              f"cold {cold_cpu:.3f} s CPU / {cold_wall:.3f} s wall, warm median {result['median_cpu_s']:.3f} s CPU / "
              f"{result['median_wall_s']:.3f} s wall", flush=True)
    return results


# --- 2. write-back ----------------------------------------------------------------------------

# writeback's module functions timed while write_back runs, and the part each belongs to.
WRITEBACK_PARTS = (
    ("probes_image", "images"),  # the probes image: 9 pages of SH slices with gutters
    ("planes_image", "images"),  # the planes image: 4 pages of plane slices
    ("write_exr", "exr"),  # three uncompressed EXR files
    ("write_vdb", "vdb"),  # the 13 OpenVDB grids' file (formats.vdb.VdbWriter, uncompressed)
    ("load_image", "datablocks"),  # the two image datablocks
    ("build_node_group", "node group"),  # the LPV Indirect group, node by node
    ("load_volume_data", "volume"),  # the Volume datablock (loads the VDB file)
    ("remove_from_material", "materials"),  # taking the last bake's nodes out of the materials ...
    ("insert_into_material", "materials"),  # ... and inserting the new group
)
# "other": the rest of write_back's wall time (file renames, datablock swaps, checks).
PART_ORDER = ("images", "exr", "vdb", "datablocks", "node group", "volume", "materials", "other")


@contextmanager
def timing_writeback_parts(seconds: dict):
    """Wrap writeback's module functions so that each call adds its wall time to seconds[part].
    write_back looks its helpers up in the module's globals at call time, so the wrappers are what
    it calls; the originals are put back on exit. Nested parts do not occur (none of these calls
    another)."""
    from addon.blender import writeback

    originals = {}

    def wrapper(function, part):
        def timed_call(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                seconds[part] = seconds.get(part, 0.0) + time.perf_counter() - start

        return timed_call

    for attribute, part in WRITEBACK_PARTS:
        originals[attribute] = getattr(writeback, attribute)
        setattr(writeback, attribute, wrapper(originals[attribute], part))
    try:
        yield seconds
    finally:
        for attribute, function in originals.items():
            setattr(writeback, attribute, function)


def synthetic_volume(n: int) -> LightVolume:
    """A smooth 'visible' light volume on an n^3 grid over a 4 m cube: band 0 falling off from one
    corner, band 1 along the direction the light arrives from at 0.4 of band 0, band 2 at 0.1 of it,
    every probe traced, no planes (all-zero slots: the planes image is written at its full size); a
    fully lit volume compresses as a baked one does, an almost empty one would flatter the EXR
    sizes."""
    grid = make_grid((0.0, 0.0, 0.0), (4.0, 4.0, 4.0), n)
    z, y, x = np.meshgrid(*(np.arange(k, dtype=np.float32) + 0.5 for k in grid.shape_zyx), indexing="ij")
    offset = np.stack([x, y, z]) * grid.cell_size - 0.2
    distance = np.sqrt((offset**2).sum(axis=0)) + 0.1
    band0 = np.exp(-distance / 2.0).astype(np.float32)
    radiance = np.empty((3, 9) + grid.shape_zyx, dtype=np.float32)
    for colour, tint in enumerate((1.0, 0.9, 0.8)):
        radiance[colour, 0] = tint * band0
        for k, axis in ((1, 1), (2, 2), (3, 0)):  # SH order [1, y, z, x]
            radiance[colour, k] = -0.4 * tint * band0 * offset[axis] / distance
        for k in range(4, 9):
            radiance[colour, k] = 0.1 * tint * band0 * np.cos(k * distance)
    dual = tuple(max(k - 1, 1) for k in grid.shape_zyx)
    return LightVolume(grid, radiance, probe_mask=np.ones(grid.shape_zyx, dtype=bool),
                       planes=np.zeros((4, 4) + dual, dtype=np.float32), lookup="visible")


def writeback_scene(output_dir: str) -> tuple[bpy.types.Scene, list[str]]:
    reset_scene()
    from addon.blender import properties

    if not hasattr(bpy.types.Scene, "lpv"):
        properties.register()
    scene = bpy.context.scene
    scene.lpv.output_dir = output_dir.rstrip(os.sep) + os.sep
    names = []
    for i in range(WRITEBACK_OBJECTS):
        mesh = grid_mesh(f"Box {i}", 2, 2, size=0.5)
        mesh.materials.append(grey_material(f"Material {i}", (0.3 + 0.1 * i, 0.5, 0.6)))
        obj = link(bpy.data.objects.new(f"Box {i}", mesh))
        obj.location = (0.5 + 0.5 * i, 2.0, 0.5)
        names.append(obj.name)
    return scene, names


def bench_writeback(grids, repeats: int) -> list[dict]:
    from addon.blender import properties, writeback

    print(f"\n== write-back: synthetic volume, {WRITEBACK_OBJECTS} materials, one untimed run + median of {repeats} ==", flush=True)
    results = []
    folder = tempfile.mkdtemp(prefix="lpv_bench_writeback_")
    registered_here = not hasattr(bpy.types.Scene, "lpv")
    try:
        for n in grids:
            scene, names = writeback_scene(os.path.join(folder, f"{n}"))
            volume = synthetic_volume(n)
            writeback.write_back(scene, volume, 1, names)  # untimed: first-use costs (OpenEXR import, ...)
            runs = []
            for _ in range(repeats):
                parts: dict = {}
                with timing_writeback_parts(parts):
                    cpu, wall, report = timed(lambda: writeback.write_back(scene, volume, 1, names))
                parts["other"] = wall - sum(parts.values())
                files = report["files"]["exr"] + [report["files"]["vdb"]]
                sizes = {"exr": sum(os.path.getsize(p) for p in report["files"]["exr"]), "vdb": os.path.getsize(report["files"]["vdb"])}
                runs.append({"cpu_s": cpu, "wall_s": wall, "parts_s": parts, "bytes": sizes, "files": len(files)})
            result = {
                "resolution": n, "cells": volume.grid.cell_count, "atlas": f"{report['atlas']['width']}x{report['atlas']['height']}",
                "runs": runs, "median_wall_s": median(r["wall_s"] for r in runs), "median_cpu_s": median(r["cpu_s"] for r in runs),
                "median_parts_s": {part: median(r["parts_s"].get(part, 0.0) for r in runs) for part in PART_ORDER},
                "bytes_exr": runs[-1]["bytes"]["exr"], "bytes_vdb": runs[-1]["bytes"]["vdb"],
                "volume_bytes_float32": int(volume.radiance_sh.nbytes + volume.planes.nbytes),
                # A re-bake on the same grid keeps the node group (writeback: signature unchanged).
                "node_group_reused": bool(report["node_group_reused"]),
            }
            # A live-preview refinement step: the same, without the VDB and the Volume object.
            preview_walls = [timed(lambda: writeback.write_back(scene, volume, 1, names, write_volume=False))[1] for _ in range(repeats)]
            result["median_preview_step_wall_s"] = median(preview_walls)
            results.append(result)
            parts_text = ", ".join(f"{part} {result['median_parts_s'][part] * MS:.1f}" for part in PART_ORDER)
            print(f"write-back {n}^3 (probes image {result['atlas']}): {result['median_wall_s']:.3f} s wall, "
                  f"{result['median_cpu_s']:.3f} s CPU; ms: {parts_text}; written: EXR {result['bytes_exr'] / MB:.2f} MB + "
                  f"VDB {result['bytes_vdb'] / MB:.2f} MB (the volume is {result['volume_bytes_float32'] / MB:.1f} MB as float32); "
                  f"node group {'kept' if result['node_group_reused'] else 'rebuilt'}; a preview step without the VDB: "
                  f"{result['median_preview_step_wall_s']:.3f} s wall", flush=True)
    finally:
        reset_scene()
        if registered_here and hasattr(bpy.types.Scene, "lpv"):
            properties.unregister()
        shutil.rmtree(folder, ignore_errors=True)
    return results


# --- 3. preview latency -----------------------------------------------------------------------

PREVIEW_STAGES = ("depsgraph", "signature", "extract", "bake", "write-back")
# The engine stages the preview's step reports, by transport (bake.py's stage names).
ENGINE_STAGES = {"lpv": ("rsm", "inject", "occlusion", "propagate"), "ordinates": ("rsm", "inject", "occlusion", "propagate"),
                 "rays": ("surfaces", "gather")}


def sun_object(scene) -> bpy.types.Object:
    return next(o for o in scene.objects if o.type == "LIGHT" and o.data.type == "SUN")


def preview_run(scene, sun, overrides: dict, geometry_cache) -> dict:
    """One auto-update bake after the sun turned, stage by stage, as preview.py runs it."""
    from addon.blender import pipeline, preview

    sun.rotation_euler.z += math.radians(SUN_TURN_DEGREES)
    seconds = {}
    start = time.perf_counter()
    depsgraph = bpy.context.evaluated_depsgraph_get()  # what Blender's main loop does after the edit
    seconds["depsgraph"] = time.perf_counter() - start
    start = time.perf_counter()
    preview.scene_signature(scene, depsgraph, geometry_cache, set())  # the handler's change test
    seconds["signature"] = time.perf_counter() - start
    start = time.perf_counter()
    job = pipeline.prepare(scene, depsgraph, overrides=dict(overrides))  # _start_preview
    seconds["extract"] = time.perf_counter() - start
    start = time.perf_counter()
    volume = pipeline.run_engine(job, None, None).result()  # the worker thread
    seconds["bake"] = time.perf_counter() - start
    start = time.perf_counter()
    preview._write_back(scene, job, volume, "1/1")  # _collect
    seconds["write-back"] = time.perf_counter() - start
    seconds["total"] = sum(seconds[s] for s in PREVIEW_STAGES)
    engine = {stage: volume.stats["seconds"].get(stage, 0.0) for stage in ENGINE_STAGES[volume.stats.get("transport", "lpv")]}
    return {"seconds": seconds, "engine_seconds": engine, "backend": volume.stats["backend"],
            "triangles": job.extraction.triangle_count, "dims": list(volume.grid.dims)}


def bench_preview(scenes, backends, preview_settings: dict, repeats: int) -> tuple[list[dict], list[str]]:
    import addon
    from addon import preview_schedule
    from addon.blender import pipeline, preview

    print(f"\n== preview latency: sun turned {SUN_TURN_DEGREES:g} degrees, then depsgraph + signature + extract + bake "
          f"+ write-back; one untimed run + median of {repeats} ==", flush=True)
    skipped = []
    if "gpu" in backends:
        gpu, failure = get_gpu()
        if gpu is None:
            skipped.append(f"gpu backend skipped: {failure}")
            print(skipped[-1])
            backends = [b for b in backends if b != "gpu"]
    results = []
    folder = tempfile.mkdtemp(prefix="lpv_bench_preview_")
    try:
        for name in scenes:
            bpy.ops.wm.open_mainfile(filepath=str(ROOT / "sample_scenes" / f"{name}.blend"))
            addon.register()
            try:
                scene = bpy.context.scene
                scene.lpv.bounds_mode = "OBJECT"
                scene.lpv.bounds_object = bpy.data.objects[BOUNDS_OBJECT_NAME]
                scene.lpv.output_dir = os.path.join(folder, name) + os.sep
                sun = sun_object(scene)
                sun.rotation_mode = "XYZ"  # the samples keep a quaternion
                geometry_cache = preview._GeometryCache()
                rays = pipeline.transport_name(scene.lpv.transport, scene.lpv.backend) == "rays"  # 'auto' as the bake decides it
                for backend in backends:
                    for iterations in preview_settings["iterations"][:1] if rays else preview_settings["iterations"]:
                        # The first refinement step, which bakes preview_schedule.PREVIEW_BOUNCES bounce: the live
                        # preview's own for the rays transport, the given sizes for the lpv one.
                        overrides = ({**preview.refinement_steps(scene.lpv)[0], "backend": backend} if rays else
                                     {"resolution": preview_settings["resolution"], "iterations": iterations,
                                      "rsm_size": preview_settings["rsm_size"], "backend": backend,
                                      "bounces": preview_schedule.PREVIEW_BOUNCES})
                        label = (f"probes {overrides['probe_budget']} rays {overrides['rays']}" if rays else
                                 f"it {iterations:<3} rsm {overrides['rsm_size']}")
                        preview_run(scene, sun, overrides, geometry_cache)  # warm-up: shaders, first writes
                        runs = [preview_run(scene, sun, overrides, geometry_cache) for _ in range(repeats)]
                        result = {
                            "scene": name, "backend": backend, "device_backend": runs[-1]["backend"], **overrides,
                            "triangles": runs[-1]["triangles"], "dims": runs[-1]["dims"], "runs": runs,
                            "median_ms": {s: median(r["seconds"][s] for r in runs) * MS for s in (*PREVIEW_STAGES, "total")},
                            "median_engine_ms": {s: median(r["engine_seconds"][s] for r in runs) * MS for s in runs[0]["engine_seconds"]},
                        }
                        results.append(result)
                        m, e = result["median_ms"], result["median_engine_ms"]
                        dims = "x".join(map(str, result["dims"]))
                        print(f"preview  {name:<13} {backend:<4} {dims:>9} {label}: "
                              + ", ".join(f"{s} {m[s]:.1f}" for s in PREVIEW_STAGES)
                              + " (" + ", ".join(f"{s} {v:.1f}" for s, v in e.items()) + f") ms; total {m['total']:.1f} ms",
                              flush=True)
            finally:
                addon.unregister()
    finally:
        reset_scene()
        shutil.rmtree(folder, ignore_errors=True)
    return results, skipped


# --- the report -------------------------------------------------------------------------------


def print_summary(report: dict) -> None:
    print("\n== summary ==")
    if report["extraction"]:
        print("extraction                          triangles  objects  cold CPU s  cold wall s  CPU s (median)  wall s (median)")
        for r in report["extraction"]:
            print(f"  {r['case']:<32} {r['triangles']:>10,} {r['objects']:>8} {r['cold_cpu_s']:>11.3f} {r['cold_wall_s']:>12.3f} "
                  f"{r['median_cpu_s']:>15.3f} {r['median_wall_s']:>16.3f}")
    if report["writeback"]:
        print("write-back  wall s " + "".join(f"{p:>11}" for p in PART_ORDER) + "   EXR MB   VDB MB   (parts: ms)")
        for r in report["writeback"]:
            parts = "".join(f"{r['median_parts_s'][p] * MS:>11.1f}" for p in PART_ORDER)
            print(f"  {str(r['resolution']) + '^3':<9}{r['median_wall_s']:>7.3f} {parts} {r['bytes_exr'] / MB:>8.2f} {r['bytes_vdb'] / MB:>8.2f}")
        growth = writeback_growth(report["writeback"])
        if growth is not None:
            print(f"  write-back growth exponent vs cells (slope of log t vs log cells, largest two): {growth:.2f}")
    if report["preview"]:
        print("preview (ms)        backend  it   " + "  ".join(f"{s:>10}" for s in (*PREVIEW_STAGES, "total")))
        for r in report["preview"]:
            m = r["median_ms"]
            steps = r.get("iterations", r.get("rays", ""))  # lpv: iterations; rays: rays per probe
            print(f"  {r['scene']:<17} {r['backend']:<8} {steps:<4} " + "  ".join(f"{m[s]:>10.1f}" for s in (*PREVIEW_STAGES, "total")))


def writeback_growth(results: list[dict]) -> Optional[float]:
    if len(results) < 2:
        return None
    a, b = results[-2], results[-1]
    return math.log(b["median_wall_s"] / a["median_wall_s"]) / math.log(b["cells"] / a["cells"])


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tools.bench.blender", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one sample scene, few repeats (a smoke run)")
    parser.add_argument("--backends", default="gpu,cpu", help="preview backends, comma-separated: gpu, cpu (default gpu,cpu)")
    parser.add_argument("--scenes", default=None, help=f"sample scenes for the preview (default {','.join(SAMPLE_SCENES)})")
    parser.add_argument("--parts", default="extraction,writeback,preview", help="which benchmarks to run (default all three)")
    parser.add_argument("--json", metavar="PATH", help="also write every number to PATH as JSON")
    args = parser.parse_args(argv)
    args.backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    if set(args.backends) - {"gpu", "cpu"}:
        parser.error("--backends takes gpu and/or cpu")
    args.scenes = [s.strip() for s in args.scenes.split(",")] if args.scenes else list(QUICK["scenes"] if args.quick else SAMPLE_SCENES)
    if set(args.scenes) - set(SAMPLE_SCENES):
        parser.error(f"--scenes takes {', '.join(SAMPLE_SCENES)}")
    args.parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    if set(args.parts) - {"extraction", "writeback", "preview"}:
        parser.error("--parts takes extraction, writeback, preview")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    quick = args.quick
    info = {
        "cpu": f"{cpu_model()} ({os.cpu_count()} logical cores)", "load_average_at_start": load_average(),
        "blender": bpy.app.version_string, "python": platform.python_version(), "numpy": np.__version__, "quick": quick,
    }
    print("LPV Blender-side benchmark (python -m tools.bench.blender)")
    print(f"CPU: {info['cpu']}; Blender {info['blender']} (bpy module), python {info['python']}, numpy {info['numpy']}")
    print(f"load average at start: {info['load_average_at_start']} (other processes on these cores slow every figure down)")
    report = {"info": info, "extraction": [], "writeback": [], "preview": [], "skipped": []}
    from addon.blender import properties

    registered_here = False
    if "extraction" in args.parts:
        reset_scene()
        if not hasattr(bpy.types.Object, "lpv_exclude"):
            properties.register()
            registered_here = True
        try:
            report["extraction"] = bench_extraction(QUICK["triangles"] if quick else TRIANGLES,
                                                    QUICK["instances"] if quick else INSTANCES,
                                                    QUICK["repeats"] if quick else EXTRACT_REPEATS)
        finally:
            reset_scene()
            if registered_here:
                properties.unregister()
    if "writeback" in args.parts:
        report["writeback"] = bench_writeback(QUICK["writeback_grids"] if quick else WRITEBACK_GRIDS,
                                              QUICK["repeats"] if quick else WRITEBACK_REPEATS)
    if "preview" in args.parts:
        report["preview"], report["skipped"] = bench_preview(args.scenes, args.backends, QUICK["preview"] if quick else PREVIEW,
                                                             QUICK["preview_repeats"] if quick else PREVIEW_REPEATS)
    print_summary(report)
    finish_report(report, started, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())

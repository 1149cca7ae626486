"""`python -m tools.bench.blender --quick` runs and prints its numbers (it asserts nothing about
speed, and neither does this test: it checks that every figure is there, finite and positive)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from lpv_testing import ROOT

PREVIEW_STAGES = ("depsgraph", "signature", "extract", "bake", "write-back", "total")
WRITEBACK_PARTS = ("images", "exr", "vdb", "datablocks", "node group", "volume", "materials", "other")


def positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_blender_bench_quick(tmp_path):
    report_path = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "tools.bench.blender", "--quick", "--json", str(report_path)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    out = done.stdout
    for expected in ("== extraction:", "extract  one mesh ", "extract  linked duplicates", "extract  collection instances",
                     "== write-back:", "write-back 8^3", "write-back 16^3", "== preview latency:", "preview  cornell_open",
                     "== summary ==", "numbers written to"):
        assert expected in out, f"{expected!r} missing from:\n{out}"

    report = json.loads(report_path.read_text())
    assert set(report) >= {"info", "extraction", "writeback", "preview", "skipped", "wall_s"}
    assert [r["case"] for r in report["extraction"]] == ["one mesh", "one mesh, subdivision modifier", "linked duplicates",
                                                          "collection instances"]
    for r in report["extraction"]:
        assert r["triangles"] == 10_000
        assert all(positive(r[k]) for k in ("cold_cpu_s", "cold_wall_s", "median_cpu_s", "median_wall_s")), r
    assert [r["resolution"] for r in report["writeback"]] == [8, 16]
    for r in report["writeback"]:
        assert positive(r["median_wall_s"]) and positive(r["bytes_exr"]) and positive(r["bytes_vdb"]), r
        assert set(r["median_parts_s"]) == set(WRITEBACK_PARTS)
        # Every part but the remainder is a measured call; the remainder may be ~0 but never far below.
        # A re-bake on the same grid keeps the node group: then it costs nothing.
        assert r["node_group_reused"] is True and r["median_parts_s"]["node group"] == 0.0
        assert all(positive(r["median_parts_s"][p]) for p in WRITEBACK_PARTS if p not in ("other", "node group")), r["median_parts_s"]
        assert 0.0 < r["median_preview_step_wall_s"]
        assert math.isfinite(r["median_parts_s"]["other"]) and r["median_parts_s"]["other"] > -1e-3
    backends = {r["backend"] for r in report["preview"]}
    assert "cpu" in backends and ("gpu" in backends or report["skipped"]), report["skipped"]
    for r in report["preview"]:
        assert r["scene"] == "cornell_open" and r["device_backend"] == r["backend"]
        assert all(positive(r["median_ms"][s]) for s in PREVIEW_STAGES), r["median_ms"]
        assert all(positive(v) for v in r["median_engine_ms"].values()), r["median_engine_ms"]

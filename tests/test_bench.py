"""The benchmark runs and prints its numbers (it asserts nothing about speed)."""

import json
import math
import subprocess
import sys

from lpv_testing import ROOT


def test_bench_smoke():
    cmd = [sys.executable, "-m", "tools.bench.engine", "--quick", "--grids", "16", "--repeats", "1"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "== backend cpu" in done.stdout and "Mcell*it/s" in done.stdout and "peak RSS" in done.stdout


def test_scaling_smoke(tmp_path):
    report_path = tmp_path / "scaling.json"
    cmd = [sys.executable, "-m", "tools.bench.engine", "--scaling", "--quick", "--json", str(report_path)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    for expected in ("scaling along grid cells", "scaling along RSM texels", "scaling along triangles",
                     "growth exponent vs cells, cpu", "growth exponent vs texels, cpu", "growth exponent vs triangles, cpu"):
        assert expected in out, f"{expected!r} missing from:\n{out}"
    report = json.loads(report_path.read_text())
    assert set(report) >= {"info", "points", "exponents", "wall_s"}
    points = [p for p in report["points"] if p["backend"] == "cpu"]
    assert [(p["axis"], p["size_label"]) for p in points] == [
        ("grid", "8^3"), ("grid", "16^3"), ("rsm", "64^2"), ("rsm", "128^2"), ("triangles", "1e3"), ("triangles", "4e3")]
    for p in report["points"]:
        if "skipped" in p:  # only the gpu backend may be missing (no OpenGL 4.3 context)
            assert p["backend"] == "gpu", p
            continue
        assert "failed" not in p, p
        assert all(math.isfinite(v) and v > 0 for v in p["median_s"].values()), p["median_s"]
        assert p["estimate_bytes"] > 0 and p["peak_rss_growth_bytes"] is not None and p["peak_rss_growth_bytes"] >= 0
    assert [p["cells"] for p in points[:2]] == [8**3, 16**3]
    for axis in ("grid", "rsm", "triangles"):
        fit = report["exponents"][axis]["cpu"]
        assert all(math.isfinite(fit[stage]) for stage in ("rsm", "inject", "occlusion", "propagate", "total")), fit


def test_cascades_smoke():
    cmd = [sys.executable, "-m", "tools.bench.engine", "--cascades", "--cascade-cells", "8", "--backends", "cpu"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    # 200 m at a 0.1 m finest cell with 8 cells per level: 1 + ceil(log2(2000 / 8)) = 9 levels.
    assert "cascades, cpu: 9 levels of up to 8^3 cells" in done.stdout, done.stdout
    assert "level 8:" in done.stdout and "peak resident set" in done.stdout


def test_kernel_bench_reports_every_kernel(tmp_path, gpu):
    # The GPU kernels' benchmark: every kernel at every grid, with finite, positive figures; the
    # tiled kernels do the buffer kernel's arithmetic in the same order (bit-identical here), the
    # 16-bit ones are within the bound tests/test_propagation.py holds them to.
    report_path = tmp_path / "kernels.json"
    cmd = [sys.executable, "-m", "tools.bench.kernels", "--grids", "8,12", "--repeats", "1", "--iterations", "3",
           "--json", str(report_path)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "copy bandwidth measured now" in done.stdout and "of copy" in done.stdout
    report = json.loads(report_path.read_text())
    assert report["info"]["copy_gbps"] > 0
    rows = {(r["grid"], r["kernel"]): r for r in report["results"]}
    assert set(rows) == {(n, k) for n in (8, 12) for k in ("buffer", "tiled", "buffer-half", "tiled-half")}
    for (n, kernel), r in rows.items():
        assert r["cells"] == n**3
        for key in ("step_ms", "cell_iterations_per_s", "gb_per_s", "fraction_of_copy"):
            assert math.isfinite(r[key]) and r[key] > 0, (n, kernel, key, r[key])
        assert r["bytes_per_cell_step"] == (229.5 if kernel.endswith("-half") else 277.5)
        assert r["gpu_step_ms"] is None or r["gpu_step_ms"] > 0
        bound = 1e-2 if kernel.endswith("-half") else 1e-6
        assert 0.0 <= r["max_relative_difference_to_buffer"] < bound, (n, kernel, r["max_relative_difference_to_buffer"])


def test_preview_steps_smoke():
    # The propagating transports' live preview: every refinement step, then the first again after
    # the sun turns, which reuses the occlusion and the lookup's surface pieces from the cache.
    cmd = [sys.executable, "-m", "tools.bench.preview_steps", "--quick"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert [line.split(": ")[0].split(", ")[-1] for line in lines] == [
        "step 1/3 16^3 it 8 rsm 256 bounces 1", "step 2/3 16^3 it 16 rsm 512 bounces 1", "step 3/3 16^3 it 32 rsm 1024 bounces auto",
        "step 1/3 16^3 it 8 rsm 256 bounces 1", "step 1/3 16^3 it 8 rsm 256 bounces 1"], done.stdout
    assert "reused nothing" in lines[0] and all("reused occlusion, surfaces" in line for line in lines[-2:]), done.stdout

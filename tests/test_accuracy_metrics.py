"""The accuracy tool's arithmetic (no bpy): metrics, the Pareto front, Cycles' time to reach an
error, and the report files from hand-made rows."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.accuracy import metrics, report, sweep


def pixels(n=500, seed=0):
    rng = np.random.default_rng(seed)
    indirect = rng.uniform(0.1, 2.0, (n, 3))
    direct = rng.uniform(0.0, 5.0, (n, 3)) * (rng.random((n, 1)) > 0.4)
    albedo = rng.uniform(0.05, 0.9, (n, 3))
    noise = 0.01 * indirect
    return indirect, direct, albedo, noise


def test_the_reference_itself_has_no_error_but_its_noise():
    indirect, direct, albedo, noise = pixels()
    m = metrics.compare(indirect, indirect, direct, albedo, noise)
    assert m.rrmse == 0.0 and m.bias == 0.0 and m.p95_relative_error == 0.0 and m.image_rrmse == 0.0
    assert m.reference_noise_rrmse == pytest.approx(0.01, rel=1e-9) and m.within_noise
    assert m.image_rrmse_no_indirect > 0.0


def test_a_uniform_scale_is_its_bias_and_its_error():
    indirect, direct, albedo, noise = pixels()
    m = metrics.compare(1.1 * indirect, indirect, direct, albedo, noise)
    assert m.rrmse == pytest.approx(0.1) and m.bias == pytest.approx(0.1) and m.p95_relative_error == pytest.approx(0.1)
    assert not m.within_noise
    assert m.rrmse_noise_corrected == pytest.approx(math.sqrt(0.1**2 - 0.01**2))


def test_no_indirect_light_is_the_no_indirect_image_error():
    indirect, direct, albedo, noise = pixels()
    m = metrics.compare(np.zeros_like(indirect), indirect, direct, albedo, noise)
    assert m.bias == pytest.approx(-1.0) and m.rrmse == pytest.approx(1.0)
    assert m.image_rrmse == pytest.approx(m.image_rrmse_no_indirect)


def test_bad_estimates_are_refused():
    indirect, direct, albedo, noise = pixels()
    with pytest.raises(ValueError, match="NaN"):
        metrics.compare(np.full_like(indirect, np.nan), indirect, direct, albedo, noise)
    with pytest.raises(ValueError, match="shape"):
        metrics.compare(indirect[:-1], indirect, direct, albedo, noise)


def test_relative_error_image_skips_the_background_and_the_darkest_pixels():
    reference = np.ones((4, 5, 3))
    reference[0, 0] = 0.001  # below the floor: no ratio of two tiny numbers
    surface = np.ones((4, 5), dtype=bool)
    surface[3] = False
    image = metrics.relative_error_image(2.0 * reference, reference, surface)
    assert np.isnan(image[0, 0]) and np.all(np.isnan(image[3]))
    assert np.allclose(image[1:3], 1.0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.01, 100.0), st.floats(0.001, 10.0)), min_size=1, max_size=30))
def test_pareto_front_is_exactly_the_undominated_points(points):
    times, errors = np.array(points).T
    front = metrics.pareto_front(times, errors)
    for i in range(len(points)):
        dominated = np.any((times <= times[i]) & (errors < errors[i]) | (times < times[i]) & (errors <= errors[i]))
        assert front[i] == (not dominated) or (not front[i] and np.any((times == times[i]) & (errors == errors[i]) & (np.arange(len(points)) != i)))


def cycles_rows(curve):
    return [sweep.Row("s", "cycles", "Cycles path tracing", f"{n} spp", t, settings={"samples": n},
                      metrics=metrics.Metrics(e, 0, 0, 0, 0, 0, e, False, 1)) for n, t, e in curve]


def test_cycles_time_to_reach_an_error_interpolates_and_extrapolates():
    rows = cycles_rows([(1, 1.0, 0.8), (4, 4.0, 0.4), (16, 16.0, 0.2)])
    assert sweep.cycles_seconds_to_reach(rows, 0.4) == pytest.approx(4.0)
    assert sweep.cycles_seconds_to_reach(rows, 0.8 / math.sqrt(2)) == pytest.approx(2.0)
    assert sweep.cycles_seconds_to_reach(rows, 0.1) == pytest.approx(64.0)  # error ~ time^-1/2
    assert sweep.cycles_seconds_to_reach(rows, 5.0) == pytest.approx(1.0)  # the cheapest render is better
    assert sweep.cycles_seconds_to_reach([], 0.1) == math.inf


def test_sweep_points_cover_the_issue_grid_once_each():
    points = sweep.full_points("gpu")
    grid = {(p.resolution, p.iterations) for p in points if p.family == "resolution x iterations"}
    assert grid == {(r, i) for r in (16, 32, 64) for i in (8, 16, 32, 64)}
    assert {p.rsm_size for p in points} == {256, 1024, 2048}
    assert {p.occlusion for p in points} == {True, False} and {p.reemission for p in points} == {"directional", "beam", "cosine"}
    assert {p.backend for p in points} == {"gpu", "cpu"}
    keys = [(p.transport, p.resolution, p.iterations, p.rsm_size, p.occlusion, p.reemission, p.backend, p.rays, p.probe_budget)
            for p in points]
    assert len(keys) == len(set(keys))
    assert {p.transport for p in points} == {"rays", "lpv"}
    for preset in sweep.PRESETS.values():  # every preset is measured by the sweep
        assert any(sweep.Row("s", "lpv", "", "", 1.0, settings={
            "transport": p.transport, "resolution": p.resolution, "iterations": p.iterations, "rsm_size": p.rsm_size,
            "occlusion": p.occlusion, "reemission": p.reemission, "backend": p.backend, "rays": p.rays,
            "probe_budget": p.probe_budget}).matches(preset) for p in points)


def test_reports_from_rows(tmp_path):
    indirect, direct, albedo, noise = pixels()
    rows = cycles_rows([(1, 0.5, 0.9), (8, 2.0, 0.3)])
    for point, scale in ((sweep.PRESETS["final"], 1.05), (sweep.PRESETS["preview"], 1.3)):
        m = metrics.compare(scale * indirect, indirect, direct, albedo, noise)
        rows.append(sweep.Row("s", "lpv", point.family, point.label, 0.1 * scale, {"gather": 0.01},
                              {"transport": point.transport, "resolution": point.resolution, "iterations": point.iterations,
                               "rsm_size": point.rsm_size, "occlusion": point.occlusion, "reemission": point.reemission,
                               "backend": point.backend, "rays": point.rays, "probe_budget": point.probe_budget}, m))
    report.write_csv(rows, tmp_path / "a.csv")
    assert len((tmp_path / "a.csv").read_text().splitlines()) == len(rows) + 1
    text = report.presets_table(rows) + report.markdown_table(rows, "s")
    assert "| final |" in text and "| preview |" in text and "5.0%" in text
    report.plot(rows, tmp_path / "a.png")
    assert (tmp_path / "a.png").stat().st_size > 1000
    restored = [sweep.Row.from_json(r.to_json()) for r in rows]
    assert restored == rows

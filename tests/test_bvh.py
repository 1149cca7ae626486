"""The BVH of the GPU ray tracer (engine/bvh.py, shaders/bvh.glsl): its invariants, and its hits
against a brute-force numpy ray-triangle test."""

from __future__ import annotations

import numpy as np
import pytest

from addon.engine import bvh
from addon.engine.probes_gpu import trace_gpu
from lpv_testing import box, quad, random_scene

EDGE = 1e-5  # barycentric distance to an edge under which either answer is right


def brute_force(origins: np.ndarray, directions: np.ndarray, triangles: np.ndarray):
    """Closest hits by the textbook Moeller-Trumbore test in float64 against every triangle:
    (index or -1, distance or inf, ambiguous), ambiguous where some triangle is met or missed
    within EDGE of one of its edges (float32 rounding may then go either way)."""
    o = origins.astype(np.float64)[:, None]
    d = directions.astype(np.float64)[:, None]
    v = triangles.astype(np.float64)[None]
    e1, e2 = v[:, :, 1] - v[:, :, 0], v[:, :, 2] - v[:, :, 0]
    p = np.cross(d, e2)
    det = np.einsum("ntk,ntk->nt", np.broadcast_to(e1, p.shape), p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o - v[:, :, 0]
        u = np.einsum("ntk,ntk->nt", s, p) * inv
        q = np.cross(s, np.broadcast_to(e1, s.shape))
        w = np.einsum("ntk,ntk->nt", np.broadcast_to(d, q.shape), q) * inv
        t = np.einsum("ntk,ntk->nt", np.broadcast_to(e2, q.shape), q) * inv
    valid = np.isfinite(inv) & (det != 0.0)
    u, w, t = (np.where(valid, x, np.nan) for x in (u, w, t))
    with np.errstate(invalid="ignore"):
        inside = np.minimum(np.minimum(u, w), 1.0 - u - w)
    hit = valid & (inside >= 0.0) & (t > 0.0)
    distance = np.where(hit, t, np.inf)
    index = np.argmin(distance, axis=1)
    best = distance[np.arange(len(o)), index]
    index = np.where(np.isfinite(best), index, -1)
    near_edge = valid & (np.abs(inside) < EDGE) & (t > 0.0)
    # A ray grazing a triangle's plane (tiny |det|) is ill-conditioned too.
    grazing = valid & (np.abs(det) < 1e-6 * np.linalg.norm(np.cross(e1, e2), axis=-1)) & (t > 0.0) & (inside > -0.1)
    return index, best, np.any(near_edge | grazing, axis=1)


def random_rays(rng, count: int, lower, upper):
    o = rng.uniform(lower, upper, (count, 3)).astype(np.float32)
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d.astype(np.float32)


def awkward_triangles(rng) -> np.ndarray:
    """Random triangles plus degenerate ones (a point, a segment, collinear vertices), duplicated
    ones and a quad and box sharing edges."""
    loose = rng.normal(0.0, 1.0, (40, 1, 3)) + rng.normal(0.0, 0.4, (40, 3, 3))
    a = rng.normal(size=3)
    b = rng.normal(size=3)
    degenerate = np.array([[a, a, a], [a, b, b], [a, 0.5 * (a + b), b]])
    duplicated = np.repeat(loose[:3], 2, axis=0)
    parts = [loose, degenerate, duplicated, quad((-1, -1, -0.5), (2, 0, 0), (0, 2, 0)), box((0.2, 0.2, 0.2), (0.7, 0.9, 0.6))]
    return np.concatenate(parts).astype(np.float32)


def scenes():
    rng = np.random.default_rng(7)
    yield "random_scene", random_scene(3)[0].triangles
    yield "awkward", awkward_triangles(rng)
    yield "one", rng.normal(size=(1, 3, 3)).astype(np.float32)
    yield "two", quad((0, 0, 0), (1, 0, 0), (0, 1, 0))
    yield "coincident", np.repeat(rng.normal(size=(1, 3, 3)), 50, axis=0).astype(np.float32)


@pytest.mark.parametrize("count", [0, 1, 2, 3, 4, 5, 9, 100, 2000])
def test_tree_invariants_for_any_number_of_triangles(count):
    rng = np.random.default_rng(count)
    tris = (rng.normal(size=(count, 1, 3)) * 3.0 + rng.normal(0.0, 0.3, (count, 3, 3))).astype(np.float32)
    tree = bvh.build(tris)
    bvh.check(tree, tris)
    assert tree.depth <= bvh.MAX_DEPTH
    assert len(tree.triangles) == count


@pytest.mark.parametrize("name, tris", list(scenes()), ids=[n for n, _ in scenes()])
def test_tree_invariants_for_awkward_scenes(name, tris):
    tree = bvh.build(tris)
    bvh.check(tree, tris)
    # The unit normals are rays.py's (the CPU backend shades with those).
    from addon.engine.rays import _unit_normals

    assert np.array_equal(tree.triangles[:, 1:, 3], _unit_normals(tris)[tree.order])


def test_every_hit_is_reachable_through_boxes_that_the_ray_enters_before_it():
    # The property the traversal relies on: every box on the path from the root to the closest
    # triangle's leaf is entered by the ray no later than the hit (a pure numpy check).
    rng = np.random.default_rng(11)
    tris = awkward_triangles(rng)
    tree = bvh.build(tris)
    o, d = random_rays(rng, 3000, (-2, -2, -2), (2, 2, 2))
    index, distance, _ = brute_force(o, d, tris)
    ref, cnt, boxes = tree.child_reference, tree.child_count, tree.child_boxes
    where = np.empty((len(tris), 2), np.int64)  # (node, side) of each sorted triangle's leaf
    parent = np.full((len(ref), 2), -1, np.int64)  # (node, side) pointing at each inner node
    for node, side in zip(*np.nonzero(cnt >= 0)):
        if cnt[node, side] > 0:
            where[ref[node, side]:ref[node, side] + cnt[node, side]] = (node, side)
        else:
            parent[ref[node, side]] = (node, side)
    rank = np.empty(len(tris), np.int64)
    rank[tree.order] = np.arange(len(tris))
    hit = np.flatnonzero(index >= 0)
    assert len(hit) > 300
    slot = where[rank[index[hit]]]
    with np.errstate(divide="ignore", invalid="ignore"):
        while len(hit):
            lo, hi = boxes[slot[:, 0], slot[:, 1], 0], boxes[slot[:, 0], slot[:, 1], 1]
            a, b = (lo - o[hit]) / d[hit], (hi - o[hit]) / d[hit]
            a, b = np.where(np.isnan(a), -np.inf, a), np.where(np.isnan(b), np.inf, b)
            entry = np.maximum(np.minimum(a, b).max(axis=1), 0.0)
            leave = np.maximum(a, b).min(axis=1)
            assert np.all(entry <= leave) and np.all(entry <= distance[hit] * (1 + 1e-6)), "a box on the path misses the ray"
            up = parent[slot[:, 0]]
            keep = slot[:, 0] != 0
            hit, slot = hit[keep], up[keep]


@pytest.mark.parametrize("name, tris", list(scenes()), ids=[n for n, _ in scenes()])
def test_gpu_closest_hits_match_brute_force(gpu, name, tris):
    rng = np.random.default_rng(5)
    lo, hi = tris.reshape(-1, 3).min(axis=0) - 0.5, tris.reshape(-1, 3).max(axis=0) + 0.5
    o, d = random_rays(rng, 4000, lo, hi)
    # Rays aimed at triangles too (random rays miss small scenes), at random points inside them.
    pick = rng.integers(0, len(tris), 2000)
    bary = rng.dirichlet((1, 1, 1), 2000)
    target = np.einsum("nk,nkj->nj", bary, tris[pick].astype(np.float64))
    o2 = rng.uniform(lo, hi, (2000, 3))
    d2 = target - o2
    d2 /= np.maximum(np.linalg.norm(d2, axis=1, keepdims=True), 1e-30)
    o = np.concatenate([o, o2.astype(np.float32)])
    d = np.concatenate([d, d2.astype(np.float32)])
    index, distance, ambiguous = brute_force(o, d, tris)
    got, got_distance = trace_gpu(gpu.gpu, tris, o, d)
    clear = ~ambiguous
    same = got == index
    # Duplicated triangles: either copy is the right answer.
    twin = (got >= 0) & (index >= 0)
    same[twin] |= np.all(tris[np.maximum(got[twin], 0)] == tris[np.maximum(index[twin], 0)], axis=(1, 2))
    assert np.count_nonzero(index >= 0) > 500
    assert np.all(same[clear]), f"{np.count_nonzero(~same[clear])} clear rays differ"
    both = clear & (index >= 0)
    # float32 distances lose precision as 1 / cos towards grazing incidence.
    v = tris[np.maximum(index, 0)].astype(np.float64)
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    cosine = np.abs(np.einsum("ij,ij->i", normal, d)) / np.maximum(np.linalg.norm(normal, axis=1), 1e-300)
    tolerance = (1e-5 + 1e-6 / np.maximum(cosine, 1e-6)) * distance + 1e-6
    assert np.all(np.abs(got_distance[both] - distance[both]) <= tolerance[both])
    assert np.all(np.isinf(got_distance[clear & (index < 0)]))
    assert np.count_nonzero(ambiguous) < 0.01 * len(o)
    # Any hit: blocked exactly where some triangle is hit.
    blocked, _ = trace_gpu(gpu.gpu, tris, o, d, any_hit=True)
    assert np.array_equal((blocked >= 0)[clear], (index >= 0)[clear])


def test_gpu_trace_of_an_empty_scene_misses(gpu):
    got, distance = trace_gpu(gpu.gpu, np.zeros((0, 3, 3), np.float32), np.zeros((5, 3), np.float32), np.ones((5, 3), np.float32) / np.sqrt(3))
    assert np.all(got == -1) and np.all(np.isinf(distance))


def test_large_scenes_build_in_seconds():
    import time

    rng = np.random.default_rng(1)
    count = 200_000  # the test's share; 1e6 take ~5 times as long (see the report)
    tris = (rng.uniform(-10, 10, (count, 1, 3)) + rng.normal(0.0, 0.05, (count, 3, 3))).astype(np.float32)
    started = time.perf_counter()
    tree = bvh.build(tris)
    seconds = time.perf_counter() - started
    assert seconds < 10.0
    assert tree.depth <= bvh.MAX_DEPTH
    bvh.check(tree, tris)

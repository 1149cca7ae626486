"""A bounding volume hierarchy over the scene's triangles for the GPU ray tracer (shaders/bvh.glsl),
built with numpy alone.

Construction: a linear BVH (Lauterbach et al. 2009; Karras 2012). The centre of each triangle's box
gets a 30-bit Morton code (10 bits per axis, over the centres' bounding box); the triangles are sorted
by it, and the binary radix tree over the sorted codes is built top-down, one level of the tree at
a time, vectorised over that level's nodes: a node covering the sorted range [a, b] splits where
the highest bit in which code[a] and code[b] differ turns from 0 to 1 (a `np.searchsorted` for the
prefix with that bit set: every code in the range shares the bits above it). That is the binary
radix tree Karras' construction builds node-parallel; a range whose codes are all equal
(duplicated or coincident triangles) is split at its middle, where the radix tree over (code,
index) keys would split at a power of two. A node of LEAF_SIZE triangles or fewer becomes a leaf, so the depth is at most 30 +
log2(T / LEAF_SIZE) + 1 (MAX_DEPTH bounds it; the shader's stack is that deep). The boxes are then
refit bottom-up, one level at a time: a leaf's box from its triangles (`np.minimum.reduceat` over
the sorted triangles: leaves are contiguous ranges of them), an inner node's from its children.
Each box is widened by BOX_PADDING of the scene's largest coordinate, so that float32 rounding in
the shader's slab test never culls a triangle lying in a box's face (a flat box around a floor).

Layout for GLSL (float32 words; integers stored as their bits; the shader reads ivec4 and turns the
floats back with intBitsToFloat):

    nodes     (N, 4, 4) with N >= 1 inner nodes in breadth-first order, node 0 the root:
              [0] = (left box min xyz,  left reference)
              [1] = (left box max xyz,  left count)
              [2] = (right box min xyz, right reference)
              [3] = (right box max xyz, right count)
              A child with count > 0 is a leaf: triangles [reference, reference + count) of
              `triangles`; count == 0: the inner node `reference`; count == -1: no child (its box
              is empty). A scene of at most LEAF_SIZE triangles has one node, its left child a
              leaf of all of them and no right child; a scene of none, one node with no children.
    triangles (T, 4, 4) in leaf order (sorted by Morton code), Embree's Moeller-Trumbore terms:
              [0] = (v0 xyz, original index)
              [1] = (e1 = v0 - v1, unit normal x)
              [2] = (e2 = v2 - v0, unit normal y)
              [3] = (Ng = e2 x e1, unit normal z)
              The unit normal is the one rays.py reports (float64 cross product of the float32
              vertices, normalised, rounded to float32; zero for a degenerate triangle), so both
              backends shade a hit with the same normal.
    order     (T,) int64: the original index of each sorted triangle (order[i] = triangles[i, 0, 3]).

Degenerate triangles (zero area) stay in the tree and are never hit (the intersection test rejects
a zero determinant); duplicated triangles are separate leaves' entries, either may be reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEAF_SIZE = 4  # triangles per leaf at most
MORTON_BITS = 10  # per axis
MAX_DEPTH = 64  # inner-node levels at most: the traversal stack (shaders/bvh.glsl BVH_STACK)
BOX_PADDING = 2.0**-20  # of the scene's largest |coordinate|, added to every box on every side
EMPTY = -1  # a child count: no child


@dataclass
class Bvh:
    nodes: np.ndarray  # float32 (N, 4, 4), module docstring
    triangles: np.ndarray  # float32 (T, 4, 4)
    order: np.ndarray  # int64 (T,)
    depth: int  # inner-node levels (1 for a single node)
    leaves: int

    @property
    def child_reference(self) -> np.ndarray:
        """int32 (N, 2): each inner node's left and right reference."""
        return self.nodes[:, [0, 2], 3].view(np.int32)

    @property
    def child_count(self) -> np.ndarray:
        """int32 (N, 2): 0 inner node, > 0 leaf of that many triangles, -1 none."""
        return self.nodes[:, [1, 3], 3].view(np.int32)

    @property
    def child_boxes(self) -> np.ndarray:
        """float32 (N, 2, 2, 3): [node, child, min/max, xyz]."""
        return self.nodes[:, :, :3].reshape(-1, 2, 2, 3)

    @property
    def nbytes(self) -> int:
        return int(self.nodes.nbytes + self.triangles.nbytes)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """10-bit integers with two zero bits inserted after each bit (int64)."""
    v = np.asarray(v, dtype=np.int64) & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


_SPREAD = _spread_bits(np.arange(1 << MORTON_BITS))  # a table: one gather per axis


def morton_codes(points: np.ndarray) -> np.ndarray:
    """30-bit Morton codes (int64) of points (N, 3) over their bounding box (x in the highest bit
    of each triple)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    extent = hi - lo
    scale = np.divide(float(1 << MORTON_BITS), extent, out=np.zeros(3), where=extent > 0.0)
    q = np.clip(((p - lo) * scale).astype(np.int64), 0, (1 << MORTON_BITS) - 1)  # >= 0: truncation is floor
    return (_SPREAD[q[:, 0]] << 2) | (_SPREAD[q[:, 1]] << 1) | _SPREAD[q[:, 2]]


def _bit_length(x: np.ndarray) -> np.ndarray:
    """Bit length of non-negative integers below 2^31 (exact: float64 holds them)."""
    return np.frexp(x.astype(np.float64))[1].astype(np.int64)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product in the arrays' dtype (np.cross, without its overhead)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def unit_normals(triangles: np.ndarray) -> np.ndarray:
    """float32 (T, 3): as rays._unit_normals (the normals Embree hits are shaded with)."""
    v0 = triangles[:, 0].astype(np.float64)
    cross = _cross(triangles[:, 1] - v0, triangles[:, 2] - v0)
    length = np.sqrt(np.einsum("ij,ij->i", cross, cross))[:, None]
    return np.divide(cross, length, out=np.zeros_like(cross), where=length > 0.0).astype(np.float32)


def pack_triangles(triangles: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The shader's triangle records (module docstring) of triangles (T, 3, 3), in `order`."""
    t = np.ascontiguousarray(triangles, dtype=np.float32)[order]
    v0, v1, v2 = t[:, 0], t[:, 1], t[:, 2]
    e1 = v0 - v1
    e2 = v2 - v0
    ng = _cross(e2, e1)  # float32 arithmetic, as Embree's precomputed Ng
    out = np.zeros((len(t), 4, 4), dtype=np.float32)
    out[:, 0, :3] = v0
    out[:, 0, 3] = order.astype(np.int32).view(np.float32)
    out[:, 1, :3] = e1
    out[:, 2, :3] = e2
    out[:, 3, :3] = ng
    out[:, 1:4, 3] = unit_normals(t).reshape(-1, 3)
    return out


def build(triangles: np.ndarray, leaf_size: int = LEAF_SIZE) -> Bvh:
    """The BVH of triangles (T, 3, 3) (module docstring)."""
    tris = np.ascontiguousarray(np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3))
    count = len(tris)
    leaf_size = max(1, int(leaf_size))
    if count == 0:
        nodes = np.zeros((1, 4, 4), dtype=np.float32)
        nodes[0, [0, 2], :3] = np.inf
        nodes[0, [1, 3], :3] = -np.inf
        nodes[0, :, 3] = np.array([0, EMPTY, 0, EMPTY], dtype=np.int32).view(np.float32)
        return Bvh(nodes, np.zeros((0, 4, 4), np.float32), np.zeros(0, np.int64), 1, 0)

    # (Reductions over the small middle axis are slow in numpy: pairwise operations instead.)
    tri_lo = np.minimum(np.minimum(tris[:, 0], tris[:, 1]), tris[:, 2])
    tri_hi = np.maximum(np.maximum(tris[:, 0], tris[:, 1]), tris[:, 2])
    code = morton_codes(0.5 * (tri_lo.astype(np.float64) + tri_hi))  # box centres: as good as centroids
    # Sort (code, index) keys: unique, so the order does not depend on the sorting algorithm.
    key = np.sort((code << 32) | np.arange(count, dtype=np.int64))
    order = key & 0xFFFFFFFF
    code = key >> 32
    tri_lo = tri_lo[order]
    tri_hi = tri_hi[order]
    magnitude = float(max(-tri_lo.min(), tri_hi.max(), tri_lo.max(), -tri_hi.min()))
    pad = BOX_PADDING * magnitude + 1e-30

    # Top-down, one level at a time. Inner nodes are numbered in breadth-first order; per node the
    # two children: reference and count (0 inner, > 0 leaf).
    refs, counts, levels = [], [], []
    a = np.zeros(1, dtype=np.int64)
    b = np.full(1, count - 1, dtype=np.int64)
    next_id = 1
    if count <= leaf_size:  # one node, one leaf
        refs.append(np.array([[0, 0]], np.int64))
        counts.append(np.array([[count, EMPTY]], np.int64))
        levels.append(np.zeros(1, np.int64))
        a = a[:0]
    first_id = 0
    while len(a):
        if len(levels) >= MAX_DEPTH:
            raise RuntimeError(f"BVH deeper than {MAX_DEPTH} levels (cannot happen with {MORTON_BITS}-bit Morton codes)")
        ca, cb = code[a], code[b]
        differ = ca != cb
        split = (a + b + 1) // 2  # equal codes: the middle
        if differ.any():
            top = _bit_length(ca[differ] ^ cb[differ]) - 1  # highest differing bit
            prefix = (cb[differ] >> top) << top  # the codes of the right half start here
            split[differ] = np.searchsorted(code, prefix, side="left")
        left = np.stack([a, split - 1], axis=1)
        right = np.stack([split, b], axis=1)
        child = np.stack([left, right], axis=1)  # (n, 2 children, first/last)
        size = child[:, :, 1] - child[:, :, 0] + 1
        inner = size > leaf_size
        ref = child[:, :, 0].copy()
        n_inner = int(np.count_nonzero(inner))
        ref[inner] = next_id + np.arange(n_inner)  # row-major: left before right, node by node
        cnt = np.where(inner, 0, size)
        levels.append(first_id + np.arange(len(a), dtype=np.int64))
        refs.append(ref)
        counts.append(cnt)
        first_id += len(a)
        next_id += n_inner
        a = child[:, :, 0][inner]
        b = child[:, :, 1][inner]

    ref = np.concatenate(refs)
    cnt = np.concatenate(counts)
    nodes_count = len(ref)

    # Leaf boxes: leaves are contiguous ranges that partition the sorted triangles.
    is_leaf = cnt > 0
    leaf_first = ref[is_leaf]
    sort = np.argsort(leaf_first)
    leaf_lo = np.empty((len(leaf_first), 3), np.float32)
    leaf_hi = np.empty((len(leaf_first), 3), np.float32)
    leaf_lo[sort] = np.minimum.reduceat(tri_lo, leaf_first[sort], axis=0)
    leaf_hi[sort] = np.maximum.reduceat(tri_hi, leaf_first[sort], axis=0)
    box_lo = np.full((nodes_count, 2, 3), np.inf, np.float32)  # per node, per child
    box_hi = np.full((nodes_count, 2, 3), -np.inf, np.float32)
    box_lo[is_leaf] = leaf_lo
    box_hi[is_leaf] = leaf_hi
    # Inner children, bottom-up: a node's box is the union of its children's.
    parent_slot = np.flatnonzero((cnt == 0).reshape(-1))  # flat (node * 2 + side) of inner children
    child_of_slot = ref.reshape(-1)[parent_slot]
    slot_of_child = np.full(nodes_count, -1, np.int64)
    slot_of_child[child_of_slot] = parent_slot
    for level in reversed(levels[1:]):
        slot = slot_of_child[level]
        lo = np.minimum(box_lo[level, 0], box_lo[level, 1])
        hi = np.maximum(box_hi[level, 0], box_hi[level, 1])
        box_lo.reshape(-1, 3)[slot] = lo
        box_hi.reshape(-1, 3)[slot] = hi

    # Widen outwards, rounding away from the box in float32.
    filled = cnt >= 0
    lo64 = box_lo.astype(np.float64) - pad
    hi64 = box_hi.astype(np.float64) + pad
    lo32 = lo64.astype(np.float32)
    hi32 = hi64.astype(np.float32)
    lo32 = np.where(lo32 > lo64, np.nextafter(lo32, np.float32(-np.inf)), lo32)
    hi32 = np.where(hi32 < hi64, np.nextafter(hi32, np.float32(np.inf)), hi32)
    box_lo = np.where(filled[:, :, None], lo32, np.float32(np.inf))
    box_hi = np.where(filled[:, :, None], hi32, np.float32(-np.inf))

    nodes = np.zeros((nodes_count, 4, 4), dtype=np.float32)
    nodes[:, 0, :3] = box_lo[:, 0]
    nodes[:, 1, :3] = box_hi[:, 0]
    nodes[:, 2, :3] = box_lo[:, 1]
    nodes[:, 3, :3] = box_hi[:, 1]
    words = nodes[:, :, 3].view(np.int32)
    words[:, 0] = ref[:, 0]
    words[:, 1] = cnt[:, 0]
    words[:, 2] = ref[:, 1]
    words[:, 3] = cnt[:, 1]
    return Bvh(nodes, pack_triangles(tris, order), order.astype(np.int64), len(levels), int(np.count_nonzero(is_leaf)))


def check(bvh: Bvh, triangles: np.ndarray) -> None:
    """Assert the tree's invariants (tests): the triangle records are the input's, every triangle
    lies in exactly one leaf, the inner nodes form a tree rooted at node 0 with children after
    their parents, and each box holds its leaf's triangles or its inner child's two boxes."""
    tris = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    ref, cnt, boxes = bvh.child_reference.astype(np.int64), bvh.child_count.astype(np.int64), bvh.child_boxes
    n, count = len(ref), len(tris)
    assert np.array_equal(np.sort(bvh.order), np.arange(count)), "order is not a permutation"
    assert np.array_equal(bvh.triangles[:, 0, 3].view(np.int32), bvh.order), "original indices"
    t = tris[bvh.order]
    assert np.array_equal(bvh.triangles[:, 0, :3], t[:, 0]), "v0"
    assert np.array_equal(bvh.triangles[:, 1, :3], t[:, 0] - t[:, 1]) and np.array_equal(bvh.triangles[:, 2, :3], t[:, 2] - t[:, 0]), "edges"
    leaf = cnt > 0
    first, size = ref[leaf], cnt[leaf]
    assert np.all(size <= LEAF_SIZE) or n == 1, "a leaf holds too many triangles"
    cover = np.zeros(count + 1, np.int64)  # +1 at each leaf's first triangle, -1 past its last
    np.add.at(cover, first, 1)
    np.add.at(cover, first + size, -1)
    assert np.all(np.cumsum(cover)[:count] == 1), "a triangle is in no leaf or in several"
    inner = cnt == 0
    referenced = np.bincount(ref[inner], minlength=n)
    assert referenced[0] == 0 and np.all(referenced[1:] == 1), "the inner nodes are not a tree"
    assert np.all(ref[inner] > np.nonzero(inner)[0]), "a child before its parent"
    assert np.all(cnt >= -1)
    # Leaf boxes against their triangles' vertices.
    leaf_id = np.repeat(np.arange(len(first)), size)
    within = np.arange(len(leaf_id)) - np.repeat(np.cumsum(size) - size, size)
    verts = t[np.repeat(first, size) + within]
    lo = np.full((len(first), 3), np.inf, np.float32)
    hi = np.full((len(first), 3), -np.inf, np.float32)
    np.minimum.at(lo, leaf_id, verts.min(axis=1))
    np.maximum.at(hi, leaf_id, verts.max(axis=1))
    leaf_box = boxes[leaf]  # (L, 2, 3)
    assert np.all(leaf_box[:, 0] <= lo) and np.all(leaf_box[:, 1] >= hi), "a leaf box misses its triangles"
    # Inner boxes against their child's boxes.
    child = ref[inner]
    kids = boxes[child]  # (I, 2 sides, 2, 3)
    present = (cnt[child] >= 0)[:, :, None]
    kid_lo = np.where(present, kids[:, :, 0], np.inf).min(axis=1)
    kid_hi = np.where(present, kids[:, :, 1], -np.inf).max(axis=1)
    assert np.all(boxes[inner][:, 0] <= kid_lo) and np.all(boxes[inner][:, 1] >= kid_hi), "a box misses its child's boxes"

"""The visibility weights of one level's corner probes in the "LPV Indirect" node group: the
node-tree form of lookup.probe_irradiance_cpu's plane tests, pieces and fallback (lookup.py's
comment block gives the maths), from the planes image's texture nodes (nodelookup._plane_textures).
Every test is a clamped ramp of a value linear in the corner, so the nodes of one corner follow
from its neighbour's (visibility_factors). The nodes are made in the order Cycles' SVM compiler
keeps values alive in (nodegroup.py's docstring), which is why several values are computed or
read again where they are used: `shared` is nodelookup.Shared, `source` nodelookup.GroupLevel."""

from __future__ import annotations

from dataclasses import dataclass

from ..engine import lookup, visibility
from ..engine.grid import Grid
from .nodebuild import NodeBuilder


def corners(grid: Grid) -> list[tuple[int, int, int]]:
    """The corner probes a point reads, (px, py, pz) offsets from its cell: both along an axis with
    more than one cell, the first only along an axis with one (the other has weight 0 there)."""
    ranges = [range(2) if n > 1 else range(1) for n in grid.dims]
    return [(px, py, pz) for pz in ranges[2] for py in ranges[1] for px in ranges[0]]



BLACK = (0.0, 0.0, 0.0, 1.0)


@dataclass
class _PlaneGroup:
    """Up to three of the dual cell's planes packed into vectors (a fourth and later plane in the
    next group; unused rows: normal 0, d 0): `columns` the planes' normals per axis, `beta` their
    d, `side` s_j(x), `distance` |s_j(x)|, and the ramps of lookup.py that depend on x only
    (_side_ramps): `aligned` how much x's surface may be plane j's (clamp((|n . n_j| -
    ON_PIECE_ALIGNMENT) / 0.2, 0, 1)), `facing_piece` how much x may lie on plane j's piece
    (lookup.ON_PIECE_FACING), `not_sharp` 1 - clamp(|s_j(x)| / (ANCHOR_RAMP TOL h), 0, 1)
    and `signed` sgn(s_j(x)) TOL h (exact wherever not_sharp < 1)."""

    name: str
    rows: int
    columns: list
    beta: object
    side: object
    distance: object
    aligned: object = None
    facing_piece: object = None
    not_sharp: object = None
    signed: object = None


def _side_ramps(build: NodeBuilder, tag: str, shared, groups: list, tol: float, pieces: bool) -> None:
    """Each group's aligned, not_sharp and signed (_PlaneGroup), used by the plane tests and the
    pieces, and facing_piece for a level with pieces."""
    normal_xyz = [build.combine(c, c, c, f"{tag}Normal {'XYZ'[axis]} Splat") for axis, c in enumerate(shared.normal_xyz)]
    ramp = lookup.ANCHOR_RAMP * tol
    for group in groups:
        facing = build.vector_math("ABSOLUTE", _linear_at(build, group, normal_xyz, f"{group.name} Facing", beta=(0.0, 0.0, 0.0)),
                                   label=f"{group.name} Alignment")
        group.aligned = build.map_range(facing, (lookup.ON_PIECE_ALIGNMENT,) * 3, (lookup.ON_PIECE_ALIGNMENT + 0.2,) * 3, (0.0,) * 3,
                                        (1.0,) * 3, f"{group.name} Aligned", True)
        if pieces:
            group.facing_piece = build.map_range(facing, (lookup.ON_PIECE_FACING[0],) * 3, (lookup.ON_PIECE_FACING[1],) * 3, (0.0,) * 3,
                                                 (1.0,) * 3, f"{group.name} Facing Its Piece", True)
        group.not_sharp = build.map_range(group.distance, (0.0,) * 3, (ramp,) * 3, (1.0,) * 3, (0.0,) * 3, f"{group.name} Not Sharp", True)
        # a ramp far inside not_sharp's, so where it is not yet +-TOL h, not_sharp is 1 and the
        # tests that use it pass whatever it gives
        group.signed = build.map_range(group.side, (-1e-3 * ramp,) * 3, (1e-3 * ramp,) * 3, (-tol,) * 3, (tol,) * 3,
                                       f"{group.name} Signed Tolerance", True)


def _plane_groups(build: NodeBuilder, tag: str, planes: list, offset_xyz) -> list:
    groups = []
    for g in range(0, len(planes), 3):
        name = f"{tag}Planes {g // 3}"
        rows = planes[g : g + 3]
        components = [build.add("ShaderNodeSeparateColor", f"{tag}Plane {g + r} Normal", {0: node.outputs["Color"]}, mode="RGB").outputs[:3]
                      for r, node in enumerate(rows)] + [(0.0, 0.0, 0.0)] * (3 - len(rows))
        betas = [node.outputs["Alpha"] for node in rows] + [0.0] * (3 - len(rows))
        columns = [build.combine(*(c[axis] for c in components), f"{name} Column {'XYZ'[axis]}") for axis in range(3)]
        beta = build.combine(*betas, f"{name} Offsets")
        side = beta
        for axis in range(3):  # s_j(x) = n_j . (x - centre) + d_j
            side = build.vector_math("MULTIPLY_ADD", columns[axis], offset_xyz[axis], side, label=f"{name} Side {'XYZ'[axis]}")
        distance = build.vector_math("ABSOLUTE", side, label=f"{name} Distance")
        groups.append(_PlaneGroup(name, len(rows), columns, beta, side, distance))
    return groups


def _linear_at(build: NodeBuilder, group: _PlaneGroup, point_xyz, label: str, beta=None):
    """s_j at a point given by its offset from the dual cell's centre, (x, x, x), (y, y, y),
    (z, z, z): beta + sum_axis column_axis * point_axis (beta: the planes' d unless given; 0 gives
    n_j . point)."""
    value = group.beta if beta is None else beta
    for axis in range(3):
        value = build.vector_math("MULTIPLY_ADD", group.columns[axis], point_xyz[axis], value, label=f"{label} {'XYZ'[axis]}")
    return value


def _product(build: NodeBuilder, vectors: list, rows: int, label: str):
    """The product of the first `rows` components of the component-wise product of `vectors`."""
    product = vectors[0]
    for other in vectors[1:]:
        product = build.vector_math("MULTIPLY", product, other, label=f"{label} Product")
    parts = build.separate(product, f"{label} Rows")[:rows]
    value = parts[0]
    for part in parts[1:]:
        value = build.math("MULTIPLY", value, part, label=f"{label} Times")
    return value


def _piece_visibility(build: NodeBuilder, tag: str, shared, count: int, textures: dict, groups: list, tol: float) -> tuple:
    """lookup.py's pieces: the weight o_m of each piece m that x lies on, o = min(1, sum_m o_m),
    and per corner c the traced visibility sum_m o_m V_mc / sum_m o_m (0 where no piece counts).
    Returns (o, {corner index c: value}); tol = TOLERANCE h."""
    on_x = []
    for g, group in enumerate(groups):
        # within half the tolerance of the piece's surface (full), out to the tolerance (none):
        # |s_j(x)| less the piece's half thickness (its anchor's alpha), negative inside it
        thickness = _half_thickness(build, group, textures, g, tol)
        off_piece = build.vector_math("SUBTRACT", group.distance, thickness, label=f"{group.name} Off Piece")
        near = build.map_range(off_piece, (0.5 * tol,) * 3, (tol,) * 3, (1.0,) * 3, (0.0,) * 3, f"{group.name} Near", True)
        on_x.append(build.separate(build.vector_math("MULTIPLY", near, group.facing_piece, label=f"{group.name} On Plane"), f"{group.name} On")[:3])
    weights = []
    for m in range(count):
        name = f"{tag}Piece {m}"
        anchor = build.add("ShaderNodeSeparateColor", f"{name} Anchor XYZ", {0: textures["anchors"][m].outputs["Color"]}, mode="RGB").outputs
        anchor_xyz = [build.combine(anchor[a], anchor[a], anchor[a], f"{name} Anchor {'XYZ'[a]} Splat") for a in range(3)]
        # x on the same side of every plane k as the piece's anchor: 1 - a'_k g_k (1 - clamp(sgn(s_k(x))
        # s_k(anchor) / TOL h, 0, 1)), a Map Range of s_k(anchor) from [0, sgn TOL h] to [1 - a'_k g_k, 1],
        # with g_k = clamp(2 |s_k(anchor)| / TOL h - 1, 0, 1): a plane the anchor lies on (the piece's
        # own) tells nothing (lookup.py)
        tests = []
        for g, group in enumerate(groups):
            label = f"{name} {group.name}"
            side_anchor = _linear_at(build, group, anchor_xyz, f"{label} Anchor Side")
            apart = build.map_range(build.vector_math("ABSOLUTE", side_anchor, label=f"{label} Anchor Distance"), (0.5 * tol,) * 3,
                                    (tol,) * 3, (0.0,) * 3, (1.0,) * 3, f"{label} Anchor Apart", True)
            floor = build.map_range(apart, (0.0,) * 3, (1.0,) * 3, (1.0,) * 3, group.not_sharp, f"{label} Test Floor", True)
            tests.append(build.map_range(side_anchor, (0.0,) * 3, group.signed, floor, (1.0,) * 3, f"{label} Same Side", True))
        same_side = _product(build, tests, min(3, count), f"{name} Same Side")
        weights.append(build.math("MULTIPLY", on_x[m // 3][m % 3], same_side, label=f"{name} On"))
    total = weights[0]
    for m in range(1, count):
        total = build.math("ADD", total, weights[m], label=f"{tag}Pieces On {m}")
    share = build.math("MINIMUM", total, 1.0, label=f"{tag}Pieces Share")
    values = {}
    for half in range(2):
        colour, alpha = BLACK, 0.0
        for m in range(count):
            texture = textures["visibility"](build, m, half)
            label = f"{tag}Piece {m} Visibility {half}"
            colour = build.mix("RGBA", weights[m], colour, texture.outputs["Color"], f"{label} Sum", blend_type="ADD", clamp_factor=False)
            alpha = build.math("MULTIPLY_ADD", texture.outputs["Alpha"], weights[m], alpha, label=f"{label} Alpha Sum")
        parts = list(build.add("ShaderNodeSeparateColor", f"{tag}Pieces Visibility {half}", {0: colour}, mode="RGB").outputs[:3]) + [alpha]
        for k, part in enumerate(parts):  # a zero total gives 0 (Blender's safe division)
            values[4 * half + k] = build.math("DIVIDE", part, total, label=f"{tag}Pieces Visibility {4 * half + k}")
    return share, values


def _anchor_w(build: NodeBuilder, group, anchors: list, g: int, label: str, tol: float) -> tuple:
    """(plane group g's pieces' anchor w as a vector, unused rows 0, from `anchors`, their texture
    nodes' alpha; the flags' step, CLOSED_SIDE_STEP cells, in metres): visibility.pack_anchor_w."""
    rows = [anchors[3 * g + r].outputs["Alpha"] for r in range(group.rows)]
    return build.combine(*(rows + [0.0] * (3 - group.rows)), label), visibility.CLOSED_SIDE_STEP * tol / lookup.TOLERANCE


def _half_thickness(build: NodeBuilder, group, textures: dict, g: int, tol: float):
    """Plane group g's pieces' half thicknesses as a vector, from their anchors' alpha w = half
    thickness + step flags (visibility.unpack_anchor_w: flags = floor(w / step + 1/4), step =
    CLOSED_SIDE_STEP cells); tol = TOLERANCE h."""
    w, step = _anchor_w(build, group, textures["anchors"], g, f"{group.name} Anchor W", tol)
    flags = build.vector_math("FLOOR", build.vector_math("MULTIPLY_ADD", w, (1.0 / step,) * 3, (0.25,) * 3, label=f"{group.name} Closed Steps"),
                              label=f"{group.name} Closed Flags")
    return build.vector_math("MAXIMUM", build.vector_math("MULTIPLY_ADD", flags, (-step,) * 3, w, label=f"{group.name} Half Thickness W"),
                             (0.0, 0.0, 0.0), label=f"{group.name} Half Thickness")


def _fallback_ranges(build: NodeBuilder, tag: str, shared, textures: dict, groups: list, back_beta, tol: float) -> list:
    """Per plane group, rho_j of lookup._fallback_tests for every corner (lookup._fallback_sides):
    max(clamp(d_j / (ANCHOR_RAMP TOL h), -1, 1) - PARALLEL_LEFT_OUT l_j, (PARALLEL_LEFT_OUT + 2) z_j
    - PARALLEL_LEFT_OUT - 1), with d_j = n . (anchor_j - x) = n . anchor_j + back_beta (back_beta =
    -n . (x - centre)) and z_j whether piece j closes the side of its plane that x is not on (its
    anchor's flags, visibility.unpack_anchor_w). One vector per group, and two nodes per corner and group
    (_fallback_tests): with more, two cascade levels ran out of Cycles' SVM stack; z_j is folded
    into rho_j here, before the corners, for that reason."""
    ramp = lookup.ANCHOR_RAMP * tol
    ahead = []
    anchors = [textures["anchors again"](m) for m in range(len(textures["anchors"]))]
    for m, anchor in enumerate(anchors):  # n . anchor_m from the anchor's components (a colour into a vector
        # socket would be a conversion node, which Cycles compiles after all others: nodegroup.py)
        components = build.add("ShaderNodeSeparateColor", f"{tag}Fallback Anchor {m} XYZ", {0: anchor.outputs["Color"]}, mode="RGB").outputs
        value = back_beta
        for axis in range(3):
            value = build.math("MULTIPLY_ADD", shared.normal_xyz[axis], components[axis], value, label=f"{tag}Anchor {m} Ahead {'XYZ'[axis]}")
        ahead.append(value)
    sides = []
    for g, group in enumerate(groups):
        rows = ahead[3 * g : 3 * g + group.rows]
        d = build.combine(*(rows + [0.0] * (3 - len(rows))), f"{group.name} Anchors Ahead")
        rho = build.map_range(d, (-ramp,) * 3, (ramp,) * 3, (-1.0,) * 3, (1.0,) * 3, f"{group.name} Anchors Side", True)
        rho = build.vector_math("MULTIPLY_ADD", group.aligned, (-lookup.PARALLEL_LEFT_OUT,) * 3, rho, label=f"{group.name} Fallback Side")
        # z_j = floor((w_j / step + 1/4) m) mod 2, m = 1 where x lies on the negative side (bit 0,
        # the positive side's flag) and 1/2 where on the positive side (bit 1): one vector alive
        # at a time (two cascade levels had no room for the flags' decoding on Cycles' SVM stack)
        w, step = _anchor_w(build, group, anchors, g, f"{group.name} Fallback Anchor W", tol)
        scale = build.map_range(group.signed, (-tol,) * 3, (tol,) * 3, (1.0 / step,) * 3, (0.5 / step,) * 3, f"{group.name} Far Flag Scale", True)
        bit = build.vector_math("MULTIPLY_ADD", w, scale, build.vector_math("MULTIPLY", scale, (0.25 * step,) * 3,
                                                                             label=f"{group.name} Far Flag Offset"),
                                label=f"{group.name} Far Flag Steps")
        closed_far = build.vector_math("MODULO", build.vector_math("FLOOR", bit, label=f"{group.name} Far Flag Floor"), (2.0, 2.0, 2.0),
                                       label=f"{group.name} Closed Far Side")
        floor = build.vector_math("MULTIPLY_ADD", closed_far, (lookup.PARALLEL_LEFT_OUT + 2.0,) * 3, (-lookup.PARALLEL_LEFT_OUT - 1.0,) * 3,
                                  label=f"{group.name} Closed Side Floor")
        sides.append(build.vector_math("MAXIMUM", rho, floor, label=f"{group.name} Fallback Side Closed"))
    return sides


def _fallback_tests(build: NodeBuilder, label: str, sides: list, tests: list, ahead_c, count: int, tol: float):
    """lookup._fallback_tests for one corner c: f = prod_j (1 - (1 - T_j) clamp(1 + rho_j n . (c - x)
    / TOL h, 0, 1)), T_j the corner's plane tests (`tests`, per group: 1 - a_j (1 - clamp(sgn(s_j(x))
    s_j(c) / TOL h, 0, 1))), rho_j from _fallback_ranges (`sides`), ahead_c = n . (c - x): per group
    a Map Range of rho_j n . (c - x) from [-TOL h, 0] to [1, T_j]. An unused plane's T is 1; tol =
    TOLERANCE h."""
    factors = [build.map_range(build.scale(rho, ahead_c, f"{label} Planes {g} Fallback Probe Side"), (-tol,) * 3, (0.0,) * 3, (1.0,) * 3, test,
                               f"{label} Planes {g} Fallback Tests", True) for g, (rho, test) in enumerate(zip(sides, tests))]
    return _product(build, factors, min(3, count), f"{label} Fallback")


def visibility_factors(build: NodeBuilder, tag: str, source, shared, textures: dict, offset, offset_xyz) -> tuple:
    """Per corner (corners), the visibility of its probe over FALLBACK: v'_i / FALLBACK (lookup.py;
    the scale makes the weights' sum comparable with the traced probes' weight directly,
    _visible_level), from `textures` (_plane_textures) and `offset` = x - the dual cell's centre
    (offset_xyz: its components, each as a vector).

    Every test is a clamped ramp of a value that is linear in the corner: the probe offset q_i =
    c_i - centre (-h/2 or +h/2 along an axis with more than one cell, 0 along one with one), so
    V_i = nu . q_i + beta with
        plane j:   V = s_j(c_i) = n_j . q_i + d_j, p_ij = clamp into [1 - a_j, 1] of
                   V / (sgn(s_j(x)) TOL h), a_j = clamp(|s_j(x)| / (TOL h) - 1, 0, 1)
        back face: V = n . (c_i - x) = n . q_i - n . (x - centre), b_i = clamp(V / (TOL h), 0, 1)
    The planes are packed three to a vector (_plane_groups): their columns (the planes' normals
    per axis) and beta give V at corner 000, and each further corner adds h times a column to a
    neighbour's V; one Map Range per corner and group does the ramps of its planes (to_min 1 - a_j
    and from_max sgn(s_j) TOL h from two Map Ranges of s_j(x)). The back-face row is done with
    floats, its ramp's to range [0, 1 / FALLBACK]. With pieces, the planes' product is blended
    with the pieces' traced visibility (_piece_visibility) before the back-face factor.

    Returns (v'_i / FALLBACK by corner, b_i f_i / FALLBACK by corner (f_i = 1 without pieces), o:
    the share of x on pieces, None for a level without them): lookup.py's fallback blends in b_i
    f_i where x is on no piece."""
    grid = source.grid
    h = grid.cell_size
    tol = lookup.TOLERANCE * h
    q000 = [-0.5 * h if n > 1 else 0.0 for n in grid.dims]
    x, y, z = shared.normal_xyz
    groups = _plane_groups(build, tag, textures["planes"], offset_xyz) if textures.get("planes") else []
    _side_ramps(build, tag, shared, groups, tol, source.pieces)
    ramps = []
    for group in groups:
        # 1 - a_j = aligned (1 - clamp(|s_j(x)| / (TOL h) - 1, 0, 1)) + (1 - aligned) not_sharp: a
        # plane x's surface may be drops nothing within the tolerance, one it crosses from
        # ANCHOR_RAMP TOL h on; and sgn(s_j(x)) TOL h (exact wherever a_j > 0). An unused row (s =
        # 0) gets 1 - a = 1 (not_sharp 1; the on-plane ramp's range [2 TOL h, TOL h] gives 1).
        on_plane = build.map_range(group.distance, (2.0 * tol,) * 3, (tol,) * 3, (0.0,) * 3, (1.0,) * 3,
                                   f"{group.name} One Minus A On Plane", True)
        difference = build.vector_math("SUBTRACT", on_plane, group.not_sharp, label=f"{group.name} One Minus A Difference")
        one_minus_a = build.vector_math("MULTIPLY_ADD", group.aligned, difference, group.not_sharp, label=f"{group.name} One Minus A")
        ramps.append((one_minus_a, group.signed))
    pieces = None
    if groups and source.pieces:  # a nested group of its own (nodebuild): about half the visibility's nodes
        part = build.subgroup(f"{tag}Pieces")
        share, traced = _piece_visibility(part, tag, shared, source.planes, textures, groups, tol)
        outputs = part.finish({"Share": share, **{f"Corner {c}": value for c, value in traced.items()}})
        pieces = (outputs["Share"], {c: outputs[f"Corner {c}"] for c in traced})

    back_beta = build.vector_math("DOT_PRODUCT", shared.negated_normal, offset, label=f"{tag}Back Face Offset")
    back = back_beta
    for axis in range(3):
        if q000[axis] != 0.0:
            back = build.math("MULTIPLY_ADD", (x, y, z)[axis], q000[axis], back, label=f"{tag}Back Face Corner 000 {'XYZ'[axis]}")
    starts = {(0, 0, 0): (back, [_linear_at(build, group, [(q,) * 3 for q in q000], f"{group.name} Corner 000") for group in groups])}
    fallback = _fallback_ranges(build, tag, shared, textures, groups, back_beta, tol) if pieces is not None else None

    # Corner by corner (the nodes of one corner together, so that few values are alive at a time):
    # V from the corner with its first set axis cleared, each group's ramps, their product.
    out, backs = {}, {}
    for corner in corners(grid):
        label = "".join(map(str, corner))
        if corner != (0, 0, 0):
            axis = next(a for a in range(3) if corner[a] == 1)
            back_before, sides_before = starts[tuple(0 if a == axis else corner[a] for a in range(3))]
            starts[corner] = (build.math("MULTIPLY_ADD", (x, y, z)[axis], h, back_before, label=f"{tag}Back Face Corner {label}"),
                              [build.vector_math("MULTIPLY_ADD", group.columns[axis], (h, h, h), before, label=f"{group.name} Corner {label}")
                               for group, before in zip(groups, sides_before)])
        back_value, sides = starts[corner]
        name = f"{tag}Visibility {label}"
        value = backs[corner] = build.map_range(back_value, 0.0, tol, 0.0, 1.0 / lookup.FALLBACK, f"{name} Back Face", False)
        if groups:
            tests = [build.map_range(side, (0.0, 0.0, 0.0), from_max, one_minus_a, (1.0,) * 3, f"{group.name} Corner {label} Tests", True)
                     for group, side, (one_minus_a, from_max) in zip(groups, sides, ramps)]
            planes = _product(build, tests, min(3, source.planes), name)
            if fallback is not None:  # b_i f_i (lookup.py)
                tested = _fallback_tests(build, name, fallback, tests, back_value, source.planes, tol)
                backs[corner] = build.math("MULTIPLY", value, tested, label=f"{name} Back Face Fallback")
            if pieces is not None:
                share, traced = pieces
                c = corner[0] + 2 * corner[1] + 4 * corner[2]
                planes = build.mix("FLOAT", share, planes, traced[c], f"{name} Pieces Or Planes")
            value = build.math("MULTIPLY", value, planes, label=f"{name} Times")
        out[corner] = value
    return out, backs, (pieces[0] if pieces is not None else None)

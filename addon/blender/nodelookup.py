"""The irradiance sub-tree of one level of the "LPV Indirect" node group: the node-tree form of
lookup.volume_irradiance_cpu for the level's lookup ('offset' or 'visible', with the planes and
pieces of visibility.py), read from the level's probes and planes images as addon.formats.atlas
lays them out. nodegroup.py's docstring describes the maths and why the nodes are made in the
order they are (Cycles' SVM stack)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from ..engine import lookup, sh
from ..engine.grid import Grid
from ..formats.atlas import PagedLayout, anchor_page, visibility_page
from .nodebuild import NodeBuilder, SequenceFrames, apply_to_image_user
from .nodevisibility import BLACK, corners, visibility_factors

# --- what the group reads -------------------------------------------------------------------------

LOOKUPS = ("visible", "offset")


@dataclass(frozen=True)
class GroupLevel:
    """What the node group reads one level from: its grid and lookup, the SH bands it reads
    (bands^2 probe pages), its planes per dual cell (0: none; 'visible' only), its images by kind
    ("probes", "planes") and whether its planes image holds the pieces (anchors, visibility)."""

    grid: Grid
    lookup: str
    bands: int
    planes: int
    images: dict
    pieces: bool = False

    @property
    def probes_layout(self) -> PagedLayout:
        return PagedLayout.probes(self.grid)

    @property
    def planes_layout(self) -> Optional[PagedLayout]:
        return PagedLayout.planes(self.grid, self.planes, self.pieces) if self.planes else None

    @property
    def pages(self) -> int:
        return self.bands**2

    def spec(self) -> dict:
        """What the level's sub-tree is a function of (and its sequence's identity: grid, lookup,
        planes; the bands only grow within a sequence)."""
        return {"grid": self.grid.to_json(), "lookup": self.lookup, "bands": int(self.bands), "planes": int(self.planes),
                "pieces": bool(self.pieces)}


def level_tag(level: int) -> str:
    """The prefix of a level's node labels: none for level 0 (its nodes are named as in a group
    without cascades), "L1 ", "L2 ", ... for the coarser levels."""
    return "" if level == 0 else f"L{level} "


class Shared:
    """The group-wide inputs of every level's sub-tree, built once on first use: the shading
    position and normal, the normal's components and negation, and the SH basis of the
    irradiance, A_j Y_j(n) (a float for Y00, sockets for the others)."""

    def __init__(self, build: NodeBuilder, position, normal) -> None:
        self.build = build
        self.position = position
        self.normal = normal
        self._xyz = None
        self._negated = None
        self._band1 = None
        self._band2 = None

    @property
    def normal_xyz(self):
        if self._xyz is None:
            self._xyz = self.build.separate(self.normal, "Normal XYZ")[:3]
        return self._xyz

    @property
    def negated_normal(self):
        if self._negated is None:
            self._negated = self.build.scale(self.normal, -1.0, "Negated Normal")
        return self._negated

    def basis(self, j: int):
        """A_j Y_j(n) of sh.SH9_ORDER: E = sum_j basis(j) L_j (sh.irradiance_basis)."""
        build, a = self.build, sh.IRRADIANCE_BAND
        if j == 0:
            return a[0] * sh.Y00
        if j < 4:
            if self._band1 is None:  # (x, y, z) * A1 Y1: Y11, Y1-1, Y10
                x, y, z = build.separate(build.scale(self.normal, a[1] * sh.Y1, "Band 1 Basis"), "Band 1 XYZ")[:3]
                self._band1 = (y, z, x)
            return self._band1[j - 1]
        if self._band2 is None:
            x, y, z = self.normal_xyz
            rotated = build.combine(y, z, x, "Normal YZX")
            products = build.vector_math("MULTIPLY", build.scale(self.normal, a[2] * sh.Y2_XY, "Band 2 XY Scale"), rotated,
                                         label="Band 2 XY YZ ZX")
            xy, yz, zx = build.separate(products, "Band 2 Products")[:3]
            squares = build.vector_math("MULTIPLY", self.normal, self.normal, label="Normal Squared")
            # For a unit normal 3 z^2 - 1 = 2 z^2 - x^2 - y^2: one dot product with the squares.
            zz = build.vector_math("DOT_PRODUCT", squares, tuple(a[2] * sh.Y2_ZZ * w for w in (-1.0, -1.0, 2.0)), label="Band 2 Y20")
            xx_yy = build.vector_math("DOT_PRODUCT", squares, (a[2] * sh.Y2_XX_YY, -a[2] * sh.Y2_XX_YY, 0.0), label="Band 2 Y22")
            self._band2 = (xy, yz, zz, zx, xx_yy)
        return self._band2[j - 4]



def _slice_uv(build: NodeBuilder, name: str, slice_index, base_uv, layout: PagedLayout, upper: bool):
    """UV of page 0's texel of slice `slice_index` (+ 1 when `upper`) for the texel whose UV within
    tile (0, 0) is base_uv, and the constant UV offset still to add for `upper` (the tile column
    is computed as one less: slice + 1's column is slice's + 1 within a row)."""
    page = layout.page
    columns = float(page.columns)
    # (s + 0.5) / columns keeps floor() away from an exact integer, where a GPU's approximate
    # division could round 2.0 down to 1.9999999 and pick the wrong tile row.
    row = build.math("FLOOR", build.math("MULTIPLY_ADD", slice_index, 1.0 / columns, (0.5 + upper) / columns, label=f"{name} Row Slices"),
                     label=f"{name} Row")
    column = build.math("MULTIPLY_ADD", row, -columns, slice_index, label=f"{name} Column")
    tile = build.combine(column, row, 0.0, f"{name} Tile")
    step = (page.tile_width / layout.width, page.tile_height / layout.height, 0.0)
    uv = build.vector_math("MULTIPLY_ADD", tile, step, base_uv, label=f"{name} UV")
    return uv, (step[0] if upper else 0.0, 0.0)


def _texel_uv(build: NodeBuilder, name: str, cell, layout: PagedLayout):
    """UV of texel `cell` (integers (x, y, *)) of tile (0, 0) of page 0: (1.5 + x, 1.5 + y) / size."""
    w, h = layout.width, layout.height
    return build.vector_math("MULTIPLY_ADD", cell, (1.0 / w, 1.0 / h, 0.0), (1.5 / w, 1.5 / h, 0.0), label=f"{name} Texel UV")


def _texture(build: NodeBuilder, label: str, uv, image, frames: SequenceFrames):
    texture = build.add("ShaderNodeTexImage", label, {"Vector": uv}, interpolation="Closest", extension="EXTEND")
    texture.image = image
    apply_to_image_user(texture.image_user, frames)
    return texture


# A UV offset far inside a texel (1/4 of one at 250,000 texels across) that float32 holds beside
# a page's offset (< 1): _plane_textures' second reads of a page.
UV_NUDGE = 1e-6


def _offset_uv(build: NodeBuilder, uv, offset, label: str):
    """uv + offset, by a Mapping node: its output is a point, the type of an Image Texture's Vector
    input. (A Vector Math output would need Cycles' automatic conversion to a point, a node
    compiled one pass later than the rest: Cycles' SVM compiler generates nodes in passes over
    the graph in creation order, each pass the nodes whose inputs are done, so every texel UV
    would be computed, and kept on the SVM stack, before any texture reads it.)"""
    if offset[0] == 0.0 and offset[1] == 0.0:
        return uv
    node = build.add("ShaderNodeMapping", label, {"Vector": uv, "Location": (offset[0], offset[1], 0.0)}, vector_type="POINT")
    return node.outputs["Vector"]


class _ProbeReader:
    """Reads the probes image's pages at every corner (corners) of cell `cell` (integers, z =
    cell_z): page(j) adds page j's texture nodes, {corner: node}. The slices' texel UVs are built
    at once, each page's nodes when it is asked for: a page's 8 texels are blended and added to the
    irradiance before the next page is read, so few values are alive at a time (Cycles' SVM
    compiles nodes in the order they were made, and 72 texels' colours at once overflow its
    stack)."""

    def __init__(self, build: NodeBuilder, tag: str, source: GroupLevel, cell, cell_z, frames: SequenceFrames) -> None:
        self.build, self.tag, self.source, self.frames = build, tag, source, frames
        self.layout = layout = source.probes_layout
        base = _texel_uv(build, f"{tag}Probe", cell, layout)
        self.slices = {0: _slice_uv(build, f"{tag}Probe Z0", cell_z, base, layout, upper=False)}
        if source.grid.dims[2] > 1:
            self.slices[1] = _slice_uv(build, f"{tag}Probe Z1", cell_z, base, layout, upper=True)

    def after(self, value) -> None:
        """Make the texel UVs of the pages read from now on depend on `value` (a float socket),
        without changing them: + 1e-30 (value, value, value)."""
        splat = self.build.combine(value, value, value, f"{self.tag}Probe Reads After")
        self.slices = {k: (self.build.vector_math("MULTIPLY_ADD", splat, (1e-30,) * 3, uv, label=f"{self.tag}Probe Z{k} UV After"), offset)
                       for k, (uv, offset) in self.slices.items()}

    def page(self, j: int, build: Optional[NodeBuilder] = None) -> dict:
        """Page j's texture nodes, made by `build` (a part of the level's tree; its own builder
        by default)."""
        build, layout = build or self.build, self.layout
        pu, pv = layout.page_offset(j)
        textures = {}
        for corner in corners(self.source.grid):
            px, py, pz = corner
            uv, (du, dv) = self.slices[pz]
            name = f"{self.tag}Probe {px}{py}{pz} Page {j}"
            page_uv = _offset_uv(build, uv, (px / layout.width + du + pu, py / layout.height + dv + pv), f"{name} UV")
            textures[corner] = _texture(build, name, page_uv, self.source.images["probes"], self.frames)
        return textures


def _cell_coordinates(build: NodeBuilder, tag: str, grid: Grid, point):
    """Cell coordinates of `point`: cell centres on integers (not clamped)."""
    h = grid.cell_size
    raw = build.vector_math("MULTIPLY_ADD", point, (1.0 / h,) * 3, tuple(-o / h - 0.5 for o in grid.origin), label=f"{tag}Cell")
    return raw


def _clamped_cell(build: NodeBuilder, tag: str, grid: Grid, raw):
    """Cell coordinates clamped to the edge cells, their lower corner i0 (at most dims - 2, as
    lookup.py and visibility.dual_cell) and the fraction u - i0 per axis: (i0, (fx, fy, fz))."""
    u = build.vector_math("MAXIMUM", raw, (0.0, 0.0, 0.0), label=f"{tag}Clamp Low")
    u = build.vector_math("MINIMUM", u, tuple(float(n - 1) for n in grid.dims), label=f"{tag}Clamp High")
    floor = build.vector_math("FLOOR", u, label=f"{tag}Floor")
    i0 = build.vector_math("MINIMUM", floor, tuple(float(max(n - 2, 0)) for n in grid.dims), label=f"{tag}Lower Corner")
    fraction = build.vector_math("SUBTRACT", u, i0, label=f"{tag}Fraction")
    return i0, build.separate(fraction, f"{tag}Fraction XYZ")[:3]


def _merge(grid: Grid, values: dict, merge) -> object:
    """Fold the corners' values along x, then y, then z (axes with more than one cell):
    merge(axis, key, a, b) combines the value at key (pick 0 on `axis`) with its neighbour."""
    for axis in range(3):
        if grid.dims[axis] <= 1:
            continue
        merged = {}
        for key, value in values.items():
            if key[axis] == 0:
                other = tuple(1 if a == axis else key[a] for a in range(3))
                merged[key] = merge(axis, key, value, values[other])
        values = merged
    return values[(0, 0, 0)]


def _blend(build: NodeBuilder, name: str, grid: Grid, textures: dict, factors: dict):
    """A page's RGB blended over the corners by a Mix tree with factors[(axis, key)]. Colour Mix
    nodes: the texels are colours, and a colour into a vector socket is a conversion node for
    Cycles (see _offset_uv: it would hold the page's texels on the stack until a later pass)."""
    values = {corner: node.outputs["Color"] for corner, node in textures.items()}
    return _merge(grid, values, lambda axis, key, a, b: build.mix(
        "RGBA", factors[(axis, key)], a, b, f"{name} Mix {'XYZ'[axis]} {''.join(map(str, key))}"))


def _accumulate(build: NodeBuilder, tag: str, shared: Shared, total, j: int, coefficient):
    """E + A_j Y_j(n) L_j (E = the sum over the pages so far; None before page 0), as a colour Mix
    node in Add mode with the basis value as its unclamped factor: A + factor * B."""
    return build.mix("RGBA", shared.basis(j), BLACK if total is None else total, coefficient,
                     f"{tag}Irradiance {sh.SH9_ORDER[j]}", blend_type="ADD", clamp_factor=False)


def _irradiance(build: NodeBuilder, tag: str, shared: Shared, source: GroupLevel, reader: _ProbeReader, factors: dict,
                first: Optional[dict] = None):
    """E = sum_j A_j Y_j(n) L_j, each page blended (_blend) and added as soon as it is read;
    `first`: page 0's texture nodes when they were read already (in `build`'s tree). Every other
    page is a nested group of its own (nodebuild: a tree costs the square of its nodes to build)."""
    total = None
    for j in range(source.pages):
        if j == 0 and first is not None:
            total = _accumulate(build, tag, shared, total, j, _blend(build, f"{tag}Page {j}", source.grid, first, factors))
            continue
        part = build.subgroup(f"{tag}Page {j}")
        textures = reader.page(j, part)
        total = _accumulate(part, tag, shared, total, j, _blend(part, f"{tag}Page {j}", source.grid, textures, factors))
        total = part.finish({"Irradiance": total})["Irradiance"]
    return total


def _offset_level(build: NodeBuilder, tag: str, source: GroupLevel, shared: Shared, frames: SequenceFrames):
    """lookup.offset_irradiance_cpu on the level: trilinear at the point moved half a cell along
    the normal, clamped to the edge cells; E (before the intensity) as a vector socket."""
    grid = source.grid
    raw = _cell_coordinates(build, tag, grid, shared.position)
    raw = build.vector_math("MULTIPLY_ADD", shared.normal, (0.5, 0.5, 0.5), raw, label=f"{tag}Half Cell Along Normal")
    i0, fraction = _clamped_cell(build, tag, grid, raw)
    cell_z = build.separate(i0, f"{tag}Lower Corner XYZ")[2]
    reader = _ProbeReader(build, tag, source, i0, cell_z, frames)
    factors = {(axis, corner): fraction[axis] for corner in corners(grid) for axis in range(3)}
    irradiance = _irradiance(build, tag, shared, source, reader, factors)
    return build.vector_math("MAXIMUM", irradiance, (0.0, 0.0, 0.0), label=f"{tag}Clamp")


def _plane_textures(build: NodeBuilder, tag: str, source: GroupLevel, cell, cell_z, frames: SequenceFrames) -> dict:
    """The planes image's texture nodes of the dual cell `cell` by page: "planes" (one per plane)
    and, for a level with pieces, "anchors" (one per piece) and "visibility", a reader of piece m's
    page `half` (builder, m, half) (corners 0-3, 4-7), atlas.anchor_page and visibility_page."""
    layout = source.planes_layout
    base = _texel_uv(build, f"{tag}Plane", cell, layout)
    uv, _ = _slice_uv(build, f"{tag}Plane Z", cell_z, base, layout, upper=False)

    def read(page: int, label: str, part: NodeBuilder = build, again: int = 0):
        # `again`: a second read of a page already read (its UV nudged by again * UV_NUDGE, far
        # inside the texel, which reads the same texel): Cycles merges identical nodes, and one
        # read for two uses far apart keeps its values on the SVM stack between them
        offset = layout.page_offset(page)
        return _texture(part, label, _offset_uv(part, uv, (offset[0] + again * UV_NUDGE, offset[1]), f"{label} UV"), source.images["planes"],
                        frames)

    count = source.planes
    nodes = {"planes": [read(k, f"{tag}Plane {k}") for k in range(count)]}
    if source.pieces:
        nodes["anchors"] = [read(anchor_page(count, m), f"{tag}Anchor {m}") for m in range(count)]
        # the fallback's own reads of the anchors (_fallback_ranges), after the pieces' part
        nodes["anchors again"] = lambda m: read(anchor_page(count, m), f"{tag}Fallback Anchor {m}", again=1)
        # Read where they are summed (_piece_visibility), by the builder given: made here with the
        # planes, their 32 values were alive on Cycles' SVM stack across the plane tests' set-up,
        # and the facing test (lookup.ON_PIECE_FACING) ran Blender 4.2's out of it.
        nodes["visibility"] = lambda part, m, half: read(visibility_page(count, m, half), f"{tag}Piece {m} Visibility {4 * half}-{4 * half + 3}",
                                                         part)
    return nodes


def _weight_tree(build: NodeBuilder, tag: str, grid: Grid, weights: dict, fraction) -> tuple[dict, object]:
    """The Mix factors that blend the corners with weights u_i = w_i * weights[i] (w_i trilinear):
    along each axis a pair (a, b) with weights W_a, W_b merges with factor f W_b / ((1 - f) W_a +
    f W_b) into one of weight (1 - f) W_a + f W_b, so the tree's result is sum_i u_i L_i /
    sum_i u_i. Returns the factors by (axis, key) and the total weight."""
    factors = {}

    def merge(axis, key, a, b):
        label = f"{tag}Weight {'XYZ'[axis]} {''.join(map(str, key))}"
        scaled = build.math("MULTIPLY", fraction[axis], b, label=f"{label} B")
        total = build.mix("FLOAT", fraction[axis], a, b, f"{label} Sum")
        factors[(axis, key)] = build.math("DIVIDE", scaled, total, label=f"{label} Factor")
        return total

    return factors, _merge(grid, weights, merge)


def _visible_level(build: NodeBuilder, tag: str, source: GroupLevel, shared: Shared, frames: SequenceFrames):
    """lookup.probe_irradiance_cpu on the level (module docstring); E before the intensity."""
    grid = source.grid
    h = grid.cell_size
    i0, fraction = _clamped_cell(build, tag, grid, _cell_coordinates(build, tag, grid, shared.position))
    cell_z = build.separate(i0, f"{tag}Lower Corner XYZ")[2]
    reader = _ProbeReader(build, tag, source, i0, cell_z, frames)
    # x - the dual cell's centre (visibility.dual_centre: i0 + 1 cells from the origin, i0 + 0.5
    # along an axis with one cell).
    centre_offset = tuple(o + (1.0 if n > 1 else 0.5) * h for o, n in zip(grid.origin, grid.dims))
    moved = build.vector_math("SUBTRACT", shared.position, centre_offset, label=f"{tag}From Origin")
    offset = build.vector_math("MULTIPLY_ADD", i0, (-h, -h, -h), moved, label=f"{tag}From Dual Centre")
    # The planes' reads and tests are a nested group (nodebuild), with a visibility per corner out.
    part = build.subgroup(f"{tag}Visibility")
    planes = _plane_textures(part, tag, source, i0, cell_z, frames) if source.planes else {}
    offset_xyz = None
    if planes:  # each component as a vector (x, x, x): a float into a vector socket is a conversion node for Cycles
        offset_xyz = [part.combine(c, c, c, f"{tag}From Dual Centre {'XYZ'[axis]}")
                      for axis, c in enumerate(part.separate(offset, f"{tag}From Dual Centre XYZ")[:3])]
    factors, backs, on_share = visibility_factors(part, tag, source, shared, planes, offset, offset_xyz)
    names = {corner: "".join(map(str, corner)) for corner in factors}
    extra = {"Pieces Share": on_share} if on_share is not None else {}
    outputs = part.finish({**{f"Corner {names[c]}": value for c, value in factors.items()},
                           **{f"Back {names[c]}": value for c, value in backs.items()}, **extra})
    first = reader.page(0)  # page 0's alpha is the probe mask; read after the visibility, which needs many values at once
    masks = {corner: first[corner].outputs["Alpha"] for corner in first}
    seen = {c: build.math("MULTIPLY", masks[c], outputs[f"Corner {names[c]}"], label=f"{tag}Masked {names[c]}") for c in first}

    def trilinear(values: dict, name: str):
        return _merge(grid, values, lambda axis, key, a, b: build.mix(
            "FLOAT", fraction[axis], a, b, f"{tag}{name} {'XYZ'[axis]} {''.join(map(str, key))}"))

    # lookup.py: alpha = min(1, V / (FALLBACK W)) (the weights carry 1 / FALLBACK already; a zero W
    # gives 0, Blender's safe division, as the engine's alpha), kappa = (1 - alpha) (1 - o),
    # u_i = w_i m_i (v'_i + kappa b_i), E = (alpha + kappa) sum_i u_i E_i / sum_i u_i.
    traced = trilinear(masks, "Traced")
    alpha = build.math("DIVIDE", trilinear(seen, "Visible"), traced, label=f"{tag}Visible Share", clamp=True)
    kappa = build.math("SUBTRACT", 1.0, alpha, label=f"{tag}Fallback")
    if on_share is not None:
        off_pieces = build.math("SUBTRACT", 1.0, outputs["Pieces Share"], label=f"{tag}Off Pieces")
        kappa = build.math("MULTIPLY", kappa, off_pieces, label=f"{tag}Fallback Off Pieces")
    weights = {c: build.math("MULTIPLY_ADD", build.math("MULTIPLY", masks[c], outputs[f"Back {names[c]}"], label=f"{tag}Masked Back {names[c]}"),
                             kappa, seen[c], label=f"{tag}Corner Weight {names[c]}") for c in first}
    factors, total = _weight_tree(build, tag, grid, weights, fraction)
    # The other pages are read after the weights: each reads its texels through UVs that depend on
    # them (+ 1e-30 times the weights' sum, nothing in float32). Without that Cycles compiled every
    # page's texels before the weights (they need no later value) and held them on its stack.
    reader.after(total)
    irradiance = _irradiance(build, tag, shared, source, reader, factors, first)
    # (alpha + kappa), and 0 where no weight counts at all (the blend then gives a corner's probe;
    # the engine gives 0).
    anything = build.math("GREATER_THAN", total, 0.0, label=f"{tag}Any Weight")
    scale = build.math("MULTIPLY", build.math("ADD", alpha, kappa, label=f"{tag}Visible Or Fallback"), anything, label=f"{tag}Light Share")
    irradiance = build.scale(irradiance, scale, f"{tag}Times Visible Share")
    return build.vector_math("MAXIMUM", irradiance, (0.0, 0.0, 0.0), label=f"{tag}Clamp")


def _bounds_fade(build: NodeBuilder, tag: str, grid: Grid, position):
    """lookup.bounds_fade: 1 - d / (OUTSIDE_FADE_CELLS h) clamped to [0, 1], d the largest over the
    axes of how far `position` lies past a face of the level's box (0 inside)."""
    below = build.vector_math("SUBTRACT", tuple(grid.origin), position, label=f"{tag}Below Bounds")
    above = build.vector_math("SUBTRACT", position, tuple(grid.upper), label=f"{tag}Above Bounds")
    x, y, z = build.separate(build.vector_math("MAXIMUM", below, above, label=f"{tag}Beyond Bounds"), f"{tag}Beyond Bounds XYZ")[:3]
    outside = build.math("MAXIMUM", build.math("MAXIMUM", x, y, label=f"{tag}Beyond XY"),
                         build.math("MAXIMUM", z, 0.0, label=f"{tag}Beyond Z"), label=f"{tag}Outside Bounds")
    return build.math("MULTIPLY_ADD", outside, -1.0 / (lookup.OUTSIDE_FADE_CELLS * grid.cell_size), 1.0,
                      label=f"{tag}Bounds Fade", clamp=True)


def level_irradiance(build: NodeBuilder, level: int, source: GroupLevel, shared: Shared, frames: SequenceFrames):
    """The irradiance sub-tree of one level: lookup.volume_irradiance_cpu for its lookup, as a
    nested group ("Level k"; its pages and visibility nested in it) whose output is returned,
    faded beyond the level's box (lookup.bounds_fade)."""
    if source.lookup not in LOOKUPS:
        raise ValueError(f"unknown lookup {source.lookup!r}")
    make = _visible_level if source.lookup == "visible" else _offset_level
    tag = level_tag(level)
    part = build.subgroup(f"Level {level}")
    irradiance = part.finish({"Irradiance": make(part, tag, source, shared, frames)})["Irradiance"]
    return build.scale(irradiance, _bounds_fade(build, tag, source.grid, shared.position), f"{tag}Faded Beyond Bounds")


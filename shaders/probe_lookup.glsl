// The irradiance a LightVolume level gives at a point with a unit normal: engine/lookup.py's
// probe_irradiance_cpu ('visible', with LOOKUP_VISIBLE) or offset_irradiance_cpu ('offset'), the
// same formulas (float32; see LOOKUP_DOUBLE). Shared by lookup_probes.comp and gather_probes.comp (a further bounce
// reads the previous bounce's volume at its hits). Declares bindings 6 (radiance) and, for the
// 'visible' lookup, 7 (surfaces). LOOKUP_PLANES: the planes per dual cell (0 for none).
//
// With LOOKUP_DOUBLE the geometry (the position in cells, the trilinear weights, the plane sides and
// the back-face ramp) is computed in double precision from double positions and normals, as the
// CPU does: the 'visible' weights are ill-conditioned where the visible probes hold little of the
// weight (E is a ratio of small sums there: a change of 1e-6 in a ramp can move it by 1e-4), so
// float32 positions agree with the CPU only to about that there, and to float32 rounding
// elsewhere. The SH sums stay float32.
//
// Buffers (std430):
//   lookup_radiance: float (3, 9, nz, ny, nx), incident radiance SH9 (sh.SH9_ORDER).
//   lookup_surfaces: uint; words [0, 4 K D): the planes (K, 4, dz, dy, dx) as float bits; with
//     LOOKUP_PLANE_VISIBILITY words [lookup_visibility_offset, + 8 K D): plane_visibility
//     (K, 8, dz, dy, dx) as float bits; with LOOKUP_ANCHORS words [lookup_anchor_offset, + 4 K D):
//     the pieces' anchors and half thicknesses (K, 4, dz, dy, dx) as float bits; words [lookup_mask_offset, ...): the probe mask, bit
//     (cell & 31) of word cell >> 5.
#ifdef LOOKUP_DOUBLE
#define lreal double
#define lvec3 dvec3
#define lvec4 dvec4
#else
#define lreal float
#define lvec3 vec3
#define lvec4 vec4
#endif
layout(std430, binding = 6) readonly buffer LookupRadiance { float lookup_radiance[]; };
#ifdef LOOKUP_VISIBLE
layout(std430, binding = 7) readonly buffer LookupSurfaces { uint lookup_surfaces[]; };
uniform int lookup_mask_offset;
uniform int lookup_visibility_offset;  // LOOKUP_PLANE_VISIBILITY
uniform int lookup_anchor_offset;  // LOOKUP_ANCHORS
uniform lreal lookup_anchor_ramp;  // lookup.ANCHOR_RAMP
uniform lreal lookup_parallel_left_out;  // lookup.PARALLEL_LEFT_OUT
uniform lreal lookup_closed_step;  // visibility.CLOSED_SIDE_STEP
uniform lreal lookup_alignment;  // lookup.ON_PIECE_ALIGNMENT
uniform vec2 lookup_piece_facing;  // lookup.ON_PIECE_FACING
uniform lreal lookup_tolerance;  // lookup.TOLERANCE, in cells
uniform lreal lookup_fallback;  // lookup.FALLBACK
#endif
uniform ivec3 lookup_dims;
uniform lvec3 lookup_origin;
uniform lreal lookup_cell;
// sh.irradiance_basis(n) = lookup_basis[j] * [1, y, z, x, xy, yz, 3z^2 - 1, xz, x^2 - y^2][j].
uniform float lookup_basis[9];

void lookup_irradiance_basis(vec3 n, out float b[9]) {
    b[0] = lookup_basis[0];
    b[1] = lookup_basis[1] * n.y;
    b[2] = lookup_basis[2] * n.z;
    b[3] = lookup_basis[3] * n.x;
    b[4] = lookup_basis[4] * n.x * n.y;
    b[5] = lookup_basis[5] * n.y * n.z;
    b[6] = lookup_basis[6] * (3.0 * n.z * n.z - 1.0);
    b[7] = lookup_basis[7] * n.x * n.z;
    b[8] = lookup_basis[8] * (n.x * n.x - n.y * n.y);
}

// The probe `cell`'s radiance SH against the basis: its irradiance on the normal, per colour.
vec3 lookup_cell_irradiance(int cell, int cells, float b[9]) {
    vec3 e = vec3(0.0);
    for (int j = 0; j < 9; ++j) {
        e += b[j] * vec3(lookup_radiance[j * cells + cell], lookup_radiance[(9 + j) * cells + cell],
                         lookup_radiance[(18 + j) * cells + cell]);
    }
    return e;
}

// offset_irradiance_cpu: trilinear between cell centres half a cell along the normal.
vec3 lookup_offset(lvec3 p, lvec3 n) {
    ivec3 dims = lookup_dims;
    lreal h = lookup_cell;
    lvec3 u = clamp((p + 0.5 * h * n - lookup_origin) / h - 0.5, lvec3(0.0), lvec3(dims - 1));
    ivec3 i0 = min(ivec3(floor(u)), max(dims - 2, ivec3(0)));
    vec3 f = vec3(u - lvec3(i0));
    ivec3 i1 = min(i0 + 1, dims - 1);
    int cells = dims.x * dims.y * dims.z;
    float b[9];
    lookup_irradiance_basis(vec3(n), b);
    vec3 e = vec3(0.0);
    for (int corner = 0; corner < 8; ++corner) {
        ivec3 pick = ivec3(corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
        ivec3 c = i0 + (i1 - i0) * pick;
        vec3 w3 = mix(1.0 - f, f, vec3(pick));
        e += (w3.x * w3.y * w3.z) * lookup_cell_irradiance(c.x + dims.x * (c.y + dims.y * c.z), cells, b);
    }
    return max(e, vec3(0.0));
}

#ifdef LOOKUP_VISIBLE
// probe_irradiance_cpu: the 8 probes of the dual cell, trilinear weights times the visibility
// weights (probe mask, back-face ramp, the dual cell's plane tests or, on a plane's surface piece
// with LOOKUP_PLANE_VISIBILITY, its traced fractions); where the visible probes hold less than
// FALLBACK of the traced probes' trilinear weight, a point on a piece fades to 0 and a point on no
// piece blends in the probes in front of it (lookup.py's comment block gives the formula).
vec3 lookup_visible(lvec3 p, lvec3 n) {
    ivec3 dims = lookup_dims;
    lreal h = lookup_cell;
    lreal tolerance = lookup_tolerance * h;
    lvec3 u = clamp((p - lookup_origin) / h - 0.5, lvec3(0.0), lvec3(dims - 1));
    ivec3 i0 = min(ivec3(floor(u)), max(dims - 2, ivec3(0)));
    lvec3 f = u - lvec3(i0);
    ivec3 dual_dims = max(dims - 1, ivec3(1));
    int dual = i0.x + dual_dims.x * (i0.y + dual_dims.y * i0.z);
    int duals = dual_dims.x * dual_dims.y * dual_dims.z;
    lvec3 centre = lookup_origin + (lvec3(i0) + lvec3(mix(vec3(0.5), vec3(1.0), greaterThan(dims, ivec3(1))))) * h;
#if LOOKUP_PLANES > 0
    lvec4 plane[LOOKUP_PLANES];
    lreal across[LOOKUP_PLANES];  // a_j: how clearly p lies on one side
    lreal side_sign[LOOKUP_PLANES];
    lreal sharp[LOOKUP_PLANES];  // p clearly on one side of plane j (ANCHOR_RAMP)
    lreal along_p[LOOKUP_PLANES];  // l_j: how much p's surface may be plane j's
#ifdef LOOKUP_PLANE_VISIBILITY
    lreal on[LOOKUP_PLANES];  // o_j: p on plane j's surface piece
    lreal on_total = 0.0;
    lreal closed_far[LOOKUP_PLANES];  // z_j: piece j closes the side of its plane that p is not on
#endif
    for (int k = 0; k < LOOKUP_PLANES; ++k) {
        for (int j = 0; j < 4; ++j) plane[k][j] = lreal(uintBitsToFloat(lookup_surfaces[(k * 4 + j) * duals + dual]));
        lreal side = dot(plane[k].xyz, p - centre) + plane[k].w;
        // A plane p's own surface may be (facing along it) drops nothing within the tolerance; one
        // it crosses tells its side from lookup_anchor_ramp tolerances on (a_j in lookup.py).
        lreal facing = abs(dot(plane[k].xyz, n));
        lreal along = clamp((facing - lookup_alignment) / 0.2, 0.0, 1.0);
        along_p[k] = along;
        sharp[k] = clamp(abs(side) / (lookup_anchor_ramp * tolerance), 0.0, 1.0);
        across[k] = along * clamp(abs(side) / tolerance - 1.0, 0.0, 1.0) + (1.0 - along) * sharp[k];
        side_sign[k] = sign(side);
#ifdef LOOKUP_PLANE_VISIBILITY
        // On piece j: within half the tolerance of its surface (its half thickness off its plane)
        // and facing along its normal (lookup.ON_PIECE_FACING).
        bool used = any(notEqual(plane[k].xyz, lvec3(0.0)));
        lreal off_piece = abs(side);
#ifdef LOOKUP_ANCHORS
        // The anchor's w: the half thickness plus lookup_closed_step cells times the closed sides'
        // flags (visibility.pack_anchor_w; bit 0 the positive side, bit 1 the negative side).
        lreal w = lreal(uintBitsToFloat(lookup_surfaces[lookup_anchor_offset + (k * 4 + 3) * duals + dual]));
        lreal flags = floor(w / (lookup_closed_step * h) + 0.25);
        off_piece = max(off_piece - max(w - flags * lookup_closed_step * h, lreal(0.0)), lreal(0.0));
        lreal closed_negative = floor(0.5 * flags);
        closed_far[k] = side > 0.0 ? closed_negative : flags - 2.0 * closed_negative;  // the side p is not on
#endif
        lreal facing_piece = clamp((facing - lreal(lookup_piece_facing.x)) / lreal(lookup_piece_facing.y - lookup_piece_facing.x), 0.0, 1.0);
        on[k] = used ? clamp(2.0 - 2.0 * off_piece / tolerance, 0.0, 1.0) * facing_piece : lreal(0.0);
#endif
    }
#if defined(LOOKUP_PLANE_VISIBILITY) && defined(LOOKUP_ANCHORS)
    lreal anchor_ahead[LOOKUP_PLANES];  // d_k = n . (anchor_k - p), for the fallback's tests
#endif
#ifdef LOOKUP_PLANE_VISIBILITY
    for (int k = 0; k < LOOKUP_PLANES; ++k) {
#ifdef LOOKUP_ANCHORS
        // On piece k only on the side of every other plane that the piece's anchor lies on; a plane
        // the anchor lies on (the piece's own) tells nothing (g_jk in lookup.py).
        lvec3 anchor;
        for (int j = 0; j < 3; ++j) anchor[j] = lreal(uintBitsToFloat(lookup_surfaces[lookup_anchor_offset + (k * 4 + j) * duals + dual]));
        anchor_ahead[k] = dot(n, anchor - (p - centre));
        for (int m = 0; m < LOOKUP_PLANES; ++m) {
            lreal side_anchor = dot(plane[m].xyz, anchor) + plane[m].w;
            lreal apart = clamp(2.0 * abs(side_anchor) / tolerance - 1.0, 0.0, 1.0);
            on[k] *= 1.0 - sharp[m] * apart * (1.0 - clamp(side_sign[m] * side_anchor / tolerance, 0.0, 1.0));
        }
#endif
        on_total += on[k];
    }
#endif
#ifdef LOOKUP_PLANE_VISIBILITY
    lreal on_share = min(on_total, 1.0);
#endif
#endif
    int cells = dims.x * dims.y * dims.z;
    float b[9];
    lookup_irradiance_basis(vec3(n), b);
    // Two passes over the corners: the visible and traced weights first (alpha, kappa), then the
    // blend with weights w_i m_i (v'_i + kappa b_i f_i).
    lreal seen_weight[8], back_weight[8];
    int cell_of[8];
    lreal visible = 0.0, traced = 0.0;
    for (int corner = 0; corner < 8; ++corner) {
        seen_weight[corner] = 0.0;
        back_weight[corner] = 0.0;
        cell_of[corner] = 0;
        ivec3 pick = ivec3(corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
        ivec3 ci = min(i0 + pick, dims - 1);
        int cell = ci.x + dims.x * (ci.y + dims.y * ci.z);
        if (((lookup_surfaces[lookup_mask_offset + (cell >> 5)] >> uint(cell & 31)) & 1u) == 0u) continue;
        lvec3 w3 = mix(1.0 - f, f, lvec3(pick));
        lreal wm = w3.x * w3.y * w3.z;
        lvec3 c = lookup_origin + (lvec3(ci) + 0.5) * h;
        lreal ahead_c = dot(c - p, n);  // n . (c - p)
        lreal v = clamp(ahead_c / tolerance, 0.0, 1.0);
        lreal tests = 1.0;
        lreal fallback_tests = 1.0;  // f_i
#if LOOKUP_PLANES > 0
        lreal dropped[LOOKUP_PLANES];  // what plane k's test takes from the probe
        for (int k = 0; k < LOOKUP_PLANES; ++k) {
            lreal side_c = dot(plane[k].xyz, c - centre) + plane[k].w;
            dropped[k] = across[k] * (1.0 - clamp(side_sign[k] * side_c / tolerance, 0.0, 1.0));
            tests *= 1.0 - dropped[k];
        }
#if defined(LOOKUP_PLANE_VISIBILITY) && defined(LOOKUP_ANCHORS)
        // The fallback keeps the test of a plane j crossing p's surface for a probe on the side of
        // that surface where j's anchor is (or within a tolerance of it), and leaves out a plane
        // parallel to it: f_i in lookup.py.
        for (int j = 0; j < LOOKUP_PLANES; ++j) {
            lreal rho = max(clamp(anchor_ahead[j] / (lookup_anchor_ramp * tolerance), -1.0, 1.0) - lookup_parallel_left_out * along_p[j],
                            (lookup_parallel_left_out + 2.0) * closed_far[j] - lookup_parallel_left_out - 1.0);
            lreal on_piece = clamp(1.0 + rho * ahead_c / tolerance, 0.0, 1.0);
            fallback_tests *= 1.0 - dropped[j] * on_piece;
        }
#endif
#ifdef LOOKUP_PLANE_VISIBILITY
        lreal piece = 0.0;
        for (int k = 0; k < LOOKUP_PLANES; ++k) {
            piece += on[k] * lreal(uintBitsToFloat(lookup_surfaces[lookup_visibility_offset + (k * 8 + corner) * duals + dual]));
        }
        piece /= max(on_total, 1e-30);
        tests = on_share * piece + (1.0 - on_share) * tests;
#endif
#endif
        seen_weight[corner] = wm * v * tests;
        back_weight[corner] = wm * v * fallback_tests;
        cell_of[corner] = cell;
        visible += seen_weight[corner];
        traced += wm;
    }
    lreal alpha = (traced > 0.0) ? min(visible / (lookup_fallback * traced), lreal(1.0)) : lreal(0.0);
#if LOOKUP_PLANES > 0 && defined(LOOKUP_PLANE_VISIBILITY)
    lreal kappa = (1.0 - alpha) * (1.0 - on_share);
#else
    lreal kappa = 1.0 - alpha;
#endif
    vec3 total = vec3(0.0);
    lreal weight = 0.0;
    for (int corner = 0; corner < 8; ++corner) {
        lreal ui = seen_weight[corner] + kappa * back_weight[corner];
        if (ui != 0.0) total += float(ui) * lookup_cell_irradiance(cell_of[corner], cells, b);
        weight += ui;
    }
    vec3 e = (weight > 0.0) ? total * float((alpha + kappa) / weight) : vec3(0.0);
    return max(e, vec3(0.0));
}
#endif

// lookup.bounds_fade: 1 inside the level's box, 0 from OUTSIDE_FADE_CELLS cells beyond it.
uniform lreal lookup_outside_fade;  // lookup.OUTSIDE_FADE_CELLS
lreal lookup_bounds_fade(lvec3 p) {
    lvec3 upper = lookup_origin + lvec3(lookup_dims) * lookup_cell;
    lvec3 beyond = max(lookup_origin - p, p - upper);
    lreal outside = max(max(beyond.x, beyond.y), max(beyond.z, lreal(0.0)));
    return clamp(lreal(1.0) - outside / (lookup_outside_fade * lookup_cell), lreal(0.0), lreal(1.0));
}

// The level's own lookup, faded beyond its box; a zero normal reads nothing (lookup._check_points).
vec3 lookup_irradiance(lvec3 p, lvec3 n) {
    if (all(equal(n, lvec3(0.0)))) return vec3(0.0);
#ifdef LOOKUP_VISIBLE
    return lookup_visible(p, n) * float(lookup_bounds_fade(p));
#else
    return lookup_offset(p, n) * float(lookup_bounds_fade(p));
#endif
}

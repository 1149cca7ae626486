#version 430
// One propagation step (engine/propagate.py, PropagationGpu), one dispatch: every destination cell
// gathers the clamped, normalised, occluded flux from its 6 neighbours through their 5 faces each,
// re-emits it (directional: the source's SH restricted to the face, face_product * a; beam /
// cosine: a fixed lobe per face), writes the new state, adds it to the accumulated volume, and
// computes the new state's outflow scale for the next step (so no separate normalisation pass
// reads the state again). What occlusion removed and the clamp moved is summed per work group
// (propagate_common.glsl), not per cell.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
#ifdef HALF_STATE
layout(std430, binding = 0) readonly buffer Source { uint source[]; };
#else
layout(std430, binding = 0) readonly buffer Source { float source[]; };
#endif
layout(std430, binding = 2) buffer Accumulated { float accumulated[]; };
layout(std430, binding = 5) readonly buffer TransmittanceX { float transmittance_x[]; };
layout(std430, binding = 6) readonly buffer TransmittanceY { float transmittance_y[]; };
layout(std430, binding = 7) readonly buffer TransmittanceZ { float transmittance_z[]; };
#include "propagate_common.glsl"
uniform int use_occlusion;
uniform vec4 reemission[30];
uniform mat4 face_product[30];  // T_f[j][k] = integral over face f of Y_j Y_k (symmetric)
uniform int directional;
uniform int transmittance_index[30];

float transmittance(int axis, ivec3 lower_cell, int which) {
    // The interior face between lower_cell and its + neighbour along axis.
    ivec3 fd = grid_dims;
    fd[axis] -= 1;
    int index = which * (fd.x * fd.y * fd.z) + lower_cell.x + fd.x * (lower_cell.y + fd.y * lower_cell.z);
    if (axis == 0) return transmittance_x[index];
    if (axis == 1) return transmittance_y[index];
    return transmittance_z[index];
}

// propagate.bound_directionality: band 1 at most sqrt(3) x band 0 (a single ray), band 0 >= 0.
vec4 bound_directionality(vec4 lobe) {
    float band0 = max(lobe.x, 0.0);
    float len = length(lobe.yzw);
    float limit = 1.7320508075688772 * band0;
    return vec4(band0, (len > limit) ? lobe.yzw * (limit / len) : lobe.yzw);
}

#ifdef SOURCE_TILE
// The work group's 4 x 4 x 4 source cells and the 6 x 16 face neighbours around them, loaded once
// into shared memory: each source cell is read by up to 6 destinations, and this way by one load
// from the buffer instead of up to 6 (PropagationGpu(..., kernel="tiled")). Indexed in the 6^3 box
// around the group (box = local + 1); its 8 corners and 12 edges are never read or filled.
const int BOX = 6;
shared vec4 tile_state[3][BOX * BOX * BOX];
shared vec3 tile_scale[BOX * BOX * BOX];

int box_index(ivec3 b) { return b.x + BOX * (b.y + BOX * b.z); }

void load_tile_cell(ivec3 b, ivec3 group_origin, int cells) {
    ivec3 g = group_origin + b - 1;
    bool in_grid = all(greaterThanEqual(g, ivec3(0))) && all(lessThan(g, grid_dims));
    int i = box_index(b);
    int cell = in_grid ? cell_index(g) : 0;
    for (int ch = 0; ch < 3; ++ch) {
        tile_state[ch][i] = in_grid ? load_source(ch, cell, cells) : vec4(0.0);
        tile_scale[i][ch] = in_grid ? scales[scale_read + ch * cells + cell] : 0.0;
    }
}

void load_tile(int cells) {
    ivec3 group_origin = ivec3(gl_WorkGroupID) * 4;
    ivec3 l = ivec3(gl_LocalInvocationID);
    load_tile_cell(l + 1, group_origin, cells);
    // 96 face neighbours: entry e is face e / 16 (axis, low or high side) at (u, v) = e % 16.
    for (int e = int(gl_LocalInvocationIndex); e < 96; e += 64) {
        int face = e / 16, u = (e % 16) % 4, v = (e % 16) / 4;
        int axis = face / 2;
        ivec3 b;
        b[axis] = (face % 2 == 0) ? 0 : BOX - 1;
        b[(axis + 1) % 3] = 1 + u;
        b[(axis + 2) % 3] = 1 + v;
        load_tile_cell(b, group_origin, cells);
    }
    memoryBarrierShared();
    barrier();
}
#endif

// The source cell s's state and outflow scale (s inside the grid).
void fetch_source(ivec3 s, int cells, out vec4 a[3], out vec3 scale) {
#ifdef SOURCE_TILE
    int i = box_index(s - ivec3(gl_WorkGroupID) * 4 + 1);
    for (int ch = 0; ch < 3; ++ch) a[ch] = tile_state[ch][i];
    scale = tile_scale[i];
#else
    int src = cell_index(s);
    for (int ch = 0; ch < 3; ++ch) {
        a[ch] = load_source(ch, src, cells);
        scale[ch] = scales[scale_read + ch * cells + src];
    }
#endif
}

void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    bool inside = all(lessThan(c, grid_dims));
    int cells = cell_count();
#ifdef SOURCE_TILE
    load_tile(cells);
#endif
    vec4 gathered[3] = vec4[3](vec4(0.0), vec4(0.0), vec4(0.0));
    vec3 lost = vec3(0.0);
    for (int d = 0; d < 6 && inside; ++d) {
        int axis = d / 2;
        int sign = (d % 2 == 0) ? 1 : -1;
        ivec3 s = c;
        s[axis] -= sign;  // the source cell: light moving in direction d arrives from there
        if (s[axis] < 0 || s[axis] >= grid_dims[axis]) continue;
        ivec3 lower = (sign > 0) ? s : c;
        vec4 a[3];
        vec3 scale;
        fetch_source(s, cells, a, scale);
        // A source whose outflow scale is 0 in every colour sends nothing through any face (each
        // face flux and each directional lobe is multiplied by it): skip its 15 face evaluations.
        if (scale == vec3(0.0)) continue;
        for (int f = 0; f < 5; ++f) {
            int k = d * 5 + f;
            float t = (use_occlusion != 0) ? transmittance(axis, lower, transmittance_index[k]) : 1.0;
            for (int ch = 0; ch < 3; ++ch) {
                float raw = dot(a[ch], basis_integral[k]);
                float phi = max(0.0, raw) * scale[ch];
                if (directional != 0) {
                    if (raw > 0.0) gathered[ch] += (scale[ch] * t) * bound_directionality(face_product[k] * a[ch]);
                } else {
                    gathered[ch] += (phi * t) * reemission[k];
                }
                lost[ch] += phi * (1.0 - t);
            }
        }
    }
    vec4 excess_and_band0 = vec4(0.0);
    if (inside) {
        int cell = cell_index(c);
        for (int ch = 0; ch < 3; ++ch) {
            gathered[ch] = store_destination(ch, cell, cells, gathered[ch]);
            for (int k = 0; k < 4; ++k) accumulated[(ch * 4 + k) * cells + cell] += gathered[ch][k];
            vec2 normalisation = outflow_normalisation(gathered[ch]);
            scales[scale_write + ch * cells + cell] = normalisation.x;
            excess_and_band0[ch] = normalisation.y;
            excess_and_band0.w += gathered[ch].x;
        }
    }
    reduce_over_group(vec4(lost, 0.0), excess_and_band0);
    if (gl_LocalInvocationIndex == 0u) {
        int r = report_base();
        for (int ch = 0; ch < 3; ++ch) {
            report[r + ch] += group_sum_a[0][ch];
            report[r + 4 + ch] += report[r + 8 + ch];  // the source state's excess: it was propagated now
        }
        set_pending(group_sum_b[0]);
    }
}

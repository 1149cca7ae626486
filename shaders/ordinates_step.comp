#version 430
// One step of the discrete-ordinates propagation (engine/ordinates.py, OrdinatesGpu), one dispatch:
// each invocation is one cell, its work group 4^3 cells of one octant of directions (the dispatch's
// z covers z_groups groups of cells per octant). For each of the octant's directions and colours
// the new radiance is the upwind neighbours' radiance weighted by |w_a| / ||w||_1 and the shared
// face's transmittance; it is written, added to the accumulated volume, and its flux, the flux
// occlusion removed and the flux that left the grid are summed per work group into the report.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
layout(std430, binding = 0) readonly buffer Source { float source[]; };
layout(std430, binding = 1) writeonly buffer Destination { float destination[]; };
layout(std430, binding = 2) buffer Accumulated { float accumulated[]; };
// Three sections of 3 * groups floats: (section * 3 + colour) * groups + group. Sections: occluded
// flux and left-grid flux (W, summed over the steps so far), flux of the state written last (W).
layout(std430, binding = 3) buffer Report { float report[]; };
// Per direction: xyz = sign(w_a) |w_a| / ||w||_1 (the sign is the side light comes from), w = the
// flux factor h^2 ||w||_1 dOmega (W per unit radiance summed over cells).
layout(std430, binding = 4) readonly buffer DirectionTable { vec4 direction_table[]; };
// Entry 0 (ordinates.SHARED_FACE) of the classic face transmittance: the face between a cell and
// its + neighbour along the axis, over the grid with that axis one shorter.
layout(std430, binding = 5) readonly buffer TransmittanceX { float transmittance_x[]; };
layout(std430, binding = 6) readonly buffer TransmittanceY { float transmittance_y[]; };
layout(std430, binding = 7) readonly buffer TransmittanceZ { float transmittance_z[]; };

uniform ivec3 grid_dims;
uniform int directions_per_octant;
uniform int z_groups;
uniform int use_occlusion;

const uint GROUP_INVOCATIONS = 64u;  // local size 4 x 4 x 4 (gl.LOCAL_SIZE)
shared float partial[9][GROUP_INVOCATIONS];  // (quantity * 3 + colour): occluded, left, flux

int cell_index(ivec3 c) { return c.x + grid_dims.x * (c.y + grid_dims.y * c.z); }

float shared_face_transmittance(int axis, ivec3 lower_cell) {
    ivec3 fd = grid_dims;
    fd[axis] -= 1;
    int index = lower_cell.x + fd.x * (lower_cell.y + fd.y * lower_cell.z);
    if (axis == 0) return transmittance_x[index];
    if (axis == 1) return transmittance_y[index];
    return transmittance_z[index];
}

void main() {
    int group_z = int(gl_WorkGroupID.z);
    int octant = group_z / z_groups;
    ivec3 c = ivec3(gl_GlobalInvocationID.xy, (group_z % z_groups) * 4 + int(gl_LocalInvocationID.z));
    bool inside = all(lessThan(c, grid_dims));
    ivec3 s = ivec3(((octant & 1) != 0) ? 1 : -1, ((octant & 2) != 0) ? 1 : -1, ((octant & 4) != 0) ? 1 : -1);
    int cells = grid_dims.x * grid_dims.y * grid_dims.z;
    int cell = inside ? cell_index(c) : 0;

    // The same upwind neighbours, faces and outflow for every direction of the octant.
    bool from_inside[3];
    bool leaves[3];
    int upstream[3];
    float t[3];
    bool any_leaves = false;
    for (int a = 0; a < 3; ++a) {
        ivec3 up = c;
        up[a] -= s[a];
        from_inside[a] = inside && up[a] >= 0 && up[a] < grid_dims[a];
        upstream[a] = from_inside[a] ? cell_index(up) : 0;
        t[a] = (use_occlusion != 0 && from_inside[a]) ? shared_face_transmittance(a, (s[a] > 0) ? up : c) : 1.0;
        int down = c[a] + s[a];
        leaves[a] = inside && (down < 0 || down >= grid_dims[a]);
        any_leaves = any_leaves || leaves[a];
    }

    vec3 occluded = vec3(0.0), left = vec3(0.0), flux = vec3(0.0);
    for (int k = 0; k < directions_per_octant && inside; ++k) {
        int d = octant * directions_per_octant + k;
        vec4 row = direction_table[d];
        vec3 weight = abs(row.xyz);
        float factor = row.w;
        for (int ch = 0; ch < 3; ++ch) {
            int base = (d * 3 + ch) * cells;
            float value = 0.0;
            for (int a = 0; a < 3; ++a) {
                if (!from_inside[a]) continue;
                float moved = source[base + upstream[a]] * weight[a];
                value += moved * t[a];
                occluded[ch] += factor * moved * (1.0 - t[a]);
            }
            if (any_leaves) {
                float own = source[base + cell];
                for (int a = 0; a < 3; ++a) {
                    if (leaves[a]) left[ch] += factor * own * weight[a];
                }
            }
            destination[base + cell] = value;
            accumulated[base + cell] += value;
            flux[ch] += factor * value;
        }
    }

    uint i = gl_LocalInvocationIndex;
    for (int ch = 0; ch < 3; ++ch) {
        partial[ch][i] = occluded[ch];
        partial[3 + ch][i] = left[ch];
        partial[6 + ch][i] = flux[ch];
    }
    memoryBarrierShared();
    barrier();
    if (i == 0u) {
        int groups = int(gl_NumWorkGroups.x * gl_NumWorkGroups.y * gl_NumWorkGroups.z);
        int group = int(gl_WorkGroupID.x + gl_NumWorkGroups.x * (gl_WorkGroupID.y + gl_NumWorkGroups.y * gl_WorkGroupID.z));
        for (int q = 0; q < 9; ++q) {
            float total = 0.0;
            for (uint j = 0u; j < GROUP_INVOCATIONS; ++j) total += partial[q][j];
            int slot = q * groups + group;
            report[slot] = (q < 6) ? report[slot] + total : total;
        }
    }
}

#version 430
// Propagation, pass 2 of 2 (engine/propagate.py): every destination cell gathers the clamped,
// normalised, occluded flux from its 6 neighbours through its 5 faces each, re-emits it (directional:
// the source's SH restricted to the face, face_product * a; beam / cosine: a fixed lobe per face),
// writes the new state, adds it to the accumulated volume and records what occlusion removed.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
layout(std430, binding = 0) readonly buffer Source { float source[]; };
layout(std430, binding = 1) writeonly buffer Destination { float destination[]; };
layout(std430, binding = 2) buffer Accumulated { float accumulated[]; };
layout(std430, binding = 3) readonly buffer Scale { float outflow_scale[]; };
layout(std430, binding = 5) buffer Occluded { float occluded[]; };
layout(std430, binding = 6) readonly buffer TransmittanceX { float transmittance_x[]; };
layout(std430, binding = 7) readonly buffer TransmittanceY { float transmittance_y[]; };
layout(std430, binding = 8) readonly buffer TransmittanceZ { float transmittance_z[]; };
uniform ivec3 grid_dims;
uniform int use_occlusion;
uniform vec4 basis_integral[30];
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

void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(c, grid_dims))) return;
    int cells = grid_dims.x * grid_dims.y * grid_dims.z;
    vec4 gathered[3] = vec4[3](vec4(0.0), vec4(0.0), vec4(0.0));
    vec3 lost = vec3(0.0);
    for (int d = 0; d < 6; ++d) {
        int axis = d / 2;
        int sign = (d % 2 == 0) ? 1 : -1;
        ivec3 s = c;
        s[axis] -= sign;  // the source cell: light moving in direction d arrives from there
        if (s[axis] < 0 || s[axis] >= grid_dims[axis]) continue;
        int src = s.x + grid_dims.x * (s.y + grid_dims.y * s.z);
        ivec3 lower = (sign > 0) ? s : c;
        vec4 a[3];
        vec3 scale;
        for (int ch = 0; ch < 3; ++ch) {
            a[ch] = vec4(source[(ch * 4) * cells + src], source[(ch * 4 + 1) * cells + src],
                         source[(ch * 4 + 2) * cells + src], source[(ch * 4 + 3) * cells + src]);
            scale[ch] = outflow_scale[ch * cells + src];
        }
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
    int cell = c.x + grid_dims.x * (c.y + grid_dims.y * c.z);
    for (int ch = 0; ch < 3; ++ch) {
        for (int k = 0; k < 4; ++k) {
            int index = (ch * 4 + k) * cells + cell;
            destination[index] = gathered[ch][k];
            accumulated[index] += gathered[ch][k];
        }
        occluded[ch * cells + cell] += lost[ch];
    }
}

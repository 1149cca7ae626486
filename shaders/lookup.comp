#version 430
// Irradiance at shading points (engine/lookup.py): trilinear SH at the point moved half a cell along
// its normal, projected-area normalisation, clamped-cosine integral, clamped at zero.
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Volume { float volume[]; };  // (3, 4, nz, ny, nx)
layout(std430, binding = 1) readonly buffer Points { vec4 point_data[]; };  // position, normal
layout(std430, binding = 2) writeonly buffer Result { vec4 result[]; };
uniform ivec3 grid_dims;
uniform vec3 grid_origin;
uniform float cell_size;
uniform int point_count;
uniform int first_group;
uniform float irradiance_scale;  // <1/P> / h^2
uniform vec2 lobe;  // 0.886227, 1.023327
void main() {
    int index = (first_group + int(gl_WorkGroupID.x)) * 64 + int(gl_LocalInvocationID.x);
    if (index >= point_count) return;
    vec3 p = point_data[2 * index].xyz;
    vec3 n = point_data[2 * index + 1].xyz;
    if (all(equal(n, vec3(0.0)))) { result[index] = vec4(0.0); return; }
    vec3 u = clamp((p + 0.5 * cell_size * n - grid_origin) / cell_size - 0.5, vec3(0.0), vec3(grid_dims - 1));
    ivec3 i0 = min(ivec3(floor(u)), max(grid_dims - 2, ivec3(0)));
    vec3 f = u - vec3(i0);
    ivec3 i1 = min(i0 + 1, grid_dims - 1);
    int cells = grid_dims.x * grid_dims.y * grid_dims.z;
    vec4 a[3] = vec4[3](vec4(0.0), vec4(0.0), vec4(0.0));
    for (int corner = 0; corner < 8; ++corner) {
        ivec3 pick = ivec3(corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
        ivec3 c = i0 + (i1 - i0) * pick;
        vec3 w3 = mix(1.0 - f, f, vec3(pick));
        float w = w3.x * w3.y * w3.z;
        int cell = c.x + grid_dims.x * (c.y + grid_dims.y * c.z);
        for (int ch = 0; ch < 3; ++ch) {
            a[ch] += w * vec4(volume[(ch * 4) * cells + cell], volume[(ch * 4 + 1) * cells + cell],
                              volume[(ch * 4 + 2) * cells + cell], volume[(ch * 4 + 3) * cells + cell]);
        }
    }
    vec3 e;
    for (int ch = 0; ch < 3; ++ch) {
        float band1 = a[ch].w * n.x + a[ch].y * n.y + a[ch].z * n.z;
        e[ch] = max(0.0, irradiance_scale * (lobe.x * a[ch].x - lobe.y * band1));
    }
    result[index] = vec4(e, 0.0);
}

#version 430
// Injection (engine/inject.py): one invocation per RSM texel. A lit texel is a VPL whose cosine
// lobe of intensity goes into the cell that holds it moved half a cell along its normal, or into
// the per-coefficient "outside" slot (index = cells) so that lost flux is counted.
layout(local_size_x = 8, local_size_y = 8) in;
#include "fixed_point.glsl"
uniform sampler2D rsm_position;
uniform sampler2D rsm_normal;
uniform sampler2D rsm_flux;
uniform int rsm_size;
uniform vec3 grid_origin;
uniform float cell_size;
uniform ivec3 grid_dims;
uniform vec2 lobe;  // cosine-lobe SH factors divided by pi: intensity = flux / pi * lobe
void main() {
    ivec2 texel = ivec2(gl_GlobalInvocationID.xy);
    if (any(greaterThanEqual(texel, ivec2(rsm_size)))) return;
    vec4 position = texelFetch(rsm_position, texel, 0);
    vec3 flux = texelFetch(rsm_flux, texel, 0).rgb;
    if (position.w < 0.5 || all(equal(flux, vec3(0.0)))) return;
    vec3 normal = texelFetch(rsm_normal, texel, 0).xyz;
    vec3 vpl = position.xyz + 0.5 * cell_size * normal;
    ivec3 cell = ivec3(floor((vpl - grid_origin) / cell_size));
    int cells = grid_dims.x * grid_dims.y * grid_dims.z;
    int slot = cells;
    if (all(greaterThanEqual(cell, ivec3(0))) && all(lessThan(cell, grid_dims))) {
        slot = cell.x + grid_dims.x * (cell.y + grid_dims.y * cell.z);
    }
    vec4 basis = vec4(lobe.x, lobe.y * normal.y, lobe.y * normal.z, lobe.y * normal.x);
    for (int ch = 0; ch < 3; ++ch) {
        for (int k = 0; k < 4; ++k) {
            add_fixed_point(uint((ch * 4 + k) * (cells + 1) + slot), flux[ch] * basis[k]);
        }
    }
}

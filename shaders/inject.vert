#version 430
// Injection: one point per RSM texel (gl_VertexID), splatted with additive blending into the atlas
// texel of the cell that holds the VPL moved half a cell along its normal (engine/inject.py).
uniform sampler2D rsm_position;
uniform sampler2D rsm_normal;
uniform sampler2D rsm_flux;
uniform int rsm_size;
uniform vec3 grid_origin;
uniform float cell_size;
uniform ivec3 grid_dims;
uniform int atlas_columns;
uniform ivec2 atlas_size;
uniform vec2 lobe;  // cosine-lobe SH factors divided by pi: intensity = flux / pi * lobe
flat out vec4 v_red;
flat out vec4 v_green;
flat out vec4 v_blue;
void main() {
    ivec2 texel = ivec2(gl_VertexID % rsm_size, gl_VertexID / rsm_size);
    vec4 position = texelFetch(rsm_position, texel, 0);
    vec3 normal = texelFetch(rsm_normal, texel, 0).xyz;
    vec3 flux = texelFetch(rsm_flux, texel, 0).rgb;
    if (position.w < 0.5 || all(equal(flux, vec3(0.0)))) {
        gl_Position = vec4(2.0, 2.0, 2.0, 1.0);  // outside the clip volume: no fragment
        return;
    }
    vec3 vpl = position.xyz + 0.5 * cell_size * normal;
    ivec3 cell = ivec3(floor((vpl - grid_origin) / cell_size));
    ivec2 pixel;
    if (any(lessThan(cell, ivec3(0))) || any(greaterThanEqual(cell, grid_dims))) {
        pixel = ivec2(0, atlas_size.y - 1);  // the outside texel
    } else {
        pixel = ivec2(cell.x + grid_dims.x * (cell.z % atlas_columns),
                      cell.y + grid_dims.y * (cell.z / atlas_columns));
    }
    gl_Position = vec4((vec2(pixel) + 0.5) / vec2(atlas_size) * 2.0 - 1.0, 0.0, 1.0);
    gl_PointSize = 1.0;
    vec4 basis = vec4(lobe.x, lobe.y * normal.y, lobe.y * normal.z, lobe.y * normal.x);
    v_red = flux.r * basis;
    v_green = flux.g * basis;
    v_blue = flux.b * basis;
}

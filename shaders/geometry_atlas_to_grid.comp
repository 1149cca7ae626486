#version 430
// Copies the geometry-volume atlas into the planar corner grid: element k * corners + corner index.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
uniform sampler2D atlas_0;
uniform sampler2D atlas_1;
uniform ivec3 corner_dims;
uniform int atlas_columns;
layout(std430, binding = 0) writeonly buffer BlockingOut { float blocking_out[]; };
void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(c, corner_dims))) return;
    ivec2 pixel = ivec2(c.x + corner_dims.x * (c.z % atlas_columns), c.y + corner_dims.y * (c.z / atlas_columns));
    int corners = corner_dims.x * corner_dims.y * corner_dims.z;
    int index = c.x + corner_dims.x * (c.y + corner_dims.y * c.z);
    vec4 low = texelFetch(atlas_0, pixel, 0);
    vec4 high = texelFetch(atlas_1, pixel, 0);
    for (int k = 0; k < 4; ++k) blocking_out[k * corners + index] = low[k];
    blocking_out[4 * corners + index] = high.x;
    blocking_out[5 * corners + index] = high.y;
}

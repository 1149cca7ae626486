#version 430
// Copies the injection atlas (one RGBA32F texture per colour, z-slices tiled) into the planar grid
// buffer: element (colour * 4 + coefficient) * cells + x + nx * (y + ny * z).
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
uniform sampler2D atlas_r;
uniform sampler2D atlas_g;
uniform sampler2D atlas_b;
uniform ivec3 grid_dims;
uniform int atlas_columns;
layout(std430, binding = 0) writeonly buffer GridOut { float sh_out[]; };
void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(c, grid_dims))) return;
    ivec2 pixel = ivec2(c.x + grid_dims.x * (c.z % atlas_columns), c.y + grid_dims.y * (c.z / atlas_columns));
    int cells = grid_dims.x * grid_dims.y * grid_dims.z;
    int cell = c.x + grid_dims.x * (c.y + grid_dims.y * c.z);
    vec4 colour[3] = vec4[3](texelFetch(atlas_r, pixel, 0), texelFetch(atlas_g, pixel, 0), texelFetch(atlas_b, pixel, 0));
    for (int ch = 0; ch < 3; ++ch) {
        for (int k = 0; k < 4; ++k) {
            sh_out[(ch * 4 + k) * cells + cell] = colour[ch][k];
        }
    }
}

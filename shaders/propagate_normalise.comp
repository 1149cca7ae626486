#version 430
// Propagation, pass 1 of 2 (engine/propagate.py): per cell and colour, the scale that makes the
// clamped fluxes through the 30 target faces add up to the cell's flux; and the flux the clamp
// would have added, accumulated over steps for the report.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
layout(std430, binding = 0) readonly buffer Source { float source[]; };
layout(std430, binding = 3) writeonly buffer Scale { float outflow_scale[]; };
layout(std430, binding = 4) buffer Redistributed { float redistributed[]; };
uniform ivec3 grid_dims;
uniform vec4 basis_integral[30];
const float FLUX_PER_BAND0 = 3.5449077018110318;  // 2 sqrt(pi): integral of Y00 over the sphere
void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(c, grid_dims))) return;
    int cells = grid_dims.x * grid_dims.y * grid_dims.z;
    int cell = c.x + grid_dims.x * (c.y + grid_dims.y * c.z);
    for (int ch = 0; ch < 3; ++ch) {
        vec4 a = vec4(source[(ch * 4) * cells + cell], source[(ch * 4 + 1) * cells + cell],
                      source[(ch * 4 + 2) * cells + cell], source[(ch * 4 + 3) * cells + cell]);
        float positive = 0.0;
        for (int f = 0; f < 30; ++f) positive += max(0.0, dot(a, basis_integral[f]));
        float flux = a.x * FLUX_PER_BAND0;
        outflow_scale[ch * cells + cell] = positive > 0.0 ? flux / positive : 0.0;
        redistributed[ch * cells + cell] += positive - flux;
    }
}

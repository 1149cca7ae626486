#version 430
// Propagation, before the first step (engine/propagate.py, PropagationGpu): the outflow scale of
// the injected state and its clamp excess and band 0 per work group (propagate_common.glsl). Every
// later state's scale comes from the step that wrote it (propagate.comp), so this runs once.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
// With HALF_STATE it also writes the injected state as 16-bit floats into the destination, the
// buffer the first step reads, and computes the scale of those rounded values.
#define FLOAT_SOURCE
layout(std430, binding = 0) readonly buffer Source { float source[]; };
#include "propagate_common.glsl"

void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    bool inside = all(lessThan(c, grid_dims));
    vec4 excess_and_band0 = vec4(0.0);
    if (inside) {
        int cells = cell_count();
        int cell = cell_index(c);
        for (int ch = 0; ch < 3; ++ch) {
            vec4 a = load_source(ch, cell, cells);
#ifdef HALF_STATE
            a = store_destination(ch, cell, cells, a);
#endif
            vec2 normalisation = outflow_normalisation(a);
            scales[scale_write + ch * cells + cell] = normalisation.x;
            excess_and_band0[ch] = normalisation.y;
            excess_and_band0.w += a.x;
        }
    }
    reduce_over_group(excess_and_band0, vec4(0.0));
    if (gl_LocalInvocationIndex == 0u) set_pending(group_sum_a[0]);
}

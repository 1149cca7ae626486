// Shared by propagate_normalise.comp and propagate.comp (engine/propagate.py, PropagationGpu).
// Included after the including shader's declaration of `source` (binding 0); it declares the
// destination (1), scales (3) and report (4) buffers.
//
// Buffers (std430 floats):
//   source / destination: the light state, planar: (colour * 4 + coefficient) * cells + cell.
//   scales: two halves of 3 * cells floats, the outflow scale of the state being read
//     (offset scale_read) and of the state being written (offset scale_write); they swap each step.
//   report: REPORT_STRIDE floats per work group:
//     [0..2]  flux removed by occlusion, W per colour, summed over the steps so far
//     [4..6]  flux the negative-lobe clamp moved (the normalisation's excess), summed over the
//             states propagated so far
//     [8..10] the same excess for the state written last (not propagated yet: "pending")
//     [11]    band 0 of that state summed over the group's cells and colours (its flux /
//             FLUX_PER_BAND0), for the convergence test without reading the state back.
// Only invocation 0 of a group touches the group's report, so no atomics are needed and the sums
// are in a fixed order (deterministic).
// With HALF_STATE (PropagationGpu kernels '*-half') the states the steps read and write are 16-bit
// floats, two per uint: (colour * 2 + pair) * cells + cell holds coefficients 2 pair, 2 pair + 1,
// stored times state_scale (a power of two that puts the injected peak at 2^8, far from the 16-bit
// range's ends). The injected state stays float32: the pass before the first step converts it.
#ifdef HALF_STATE
layout(std430, binding = 1) writeonly buffer Destination { uint destination[]; };
#else
layout(std430, binding = 1) writeonly buffer Destination { float destination[]; };
#endif
layout(std430, binding = 3) buffer Scales { float scales[]; };
layout(std430, binding = 4) buffer Report { float report[]; };
uniform float state_scale;

const float FLUX_PER_BAND0 = 3.5449077018110318;  // 2 sqrt(pi): integral of Y00 over the sphere
const int REPORT_STRIDE = 12;
const uint GROUP_INVOCATIONS = 64u;  // local size 4 x 4 x 4 (gl.LOCAL_SIZE)

uniform ivec3 grid_dims;
uniform vec4 basis_integral[30];
uniform int scale_read;
uniform int scale_write;

int cell_count() { return grid_dims.x * grid_dims.y * grid_dims.z; }
int cell_index(ivec3 c) { return c.x + grid_dims.x * (c.y + grid_dims.y * c.z); }

vec4 load_source(int ch, int cell, int cells) {
#if defined(HALF_STATE) && !defined(FLOAT_SOURCE)
    return vec4(unpackHalf2x16(source[(ch * 2) * cells + cell]), unpackHalf2x16(source[(ch * 2 + 1) * cells + cell])) * (1.0 / state_scale);
#else
    return vec4(source[(ch * 4) * cells + cell], source[(ch * 4 + 1) * cells + cell],
                source[(ch * 4 + 2) * cells + cell], source[(ch * 4 + 3) * cells + cell]);
#endif
}

// Writes one colour of a cell's new state; returns it as the next step will read it (rounded to
// 16 bits with HALF_STATE), so that its outflow scale and the accumulated volume see that value.
vec4 store_destination(int ch, int cell, int cells, vec4 value) {
#ifdef HALF_STATE
    const float HALF_MAX = 65504.0;  // clamped rather than turned into inf (2^8 headroom: unreached)
    vec4 stored = clamp(value * state_scale, -HALF_MAX, HALF_MAX);
    uint low = packHalf2x16(stored.xy), high = packHalf2x16(stored.zw);
    destination[(ch * 2) * cells + cell] = low;
    destination[(ch * 2 + 1) * cells + cell] = high;
    return vec4(unpackHalf2x16(low), unpackHalf2x16(high)) * (1.0 / state_scale);
#else
    for (int k = 0; k < 4; ++k) destination[(ch * 4 + k) * cells + cell] = value[k];
    return value;
#endif
}

// propagate.outflow_normalisation for one colour's SH `a`: (scale, excess). The scale makes the
// clamped fluxes through the 30 target faces add up to the cell's flux; the excess is what the
// clamp alone would have added.
vec2 outflow_normalisation(vec4 a) {
    if (a == vec4(0.0)) return vec2(0.0);  // no light (most cells of early steps): no face to sum
    float positive = 0.0;
    for (int f = 0; f < 30; ++f) positive += max(0.0, dot(a, basis_integral[f]));
    float flux = a.x * FLUX_PER_BAND0;
    return vec2(positive > 0.0 ? flux / positive : 0.0, positive - flux);
}

shared vec4 group_sum_a[GROUP_INVOCATIONS];
shared vec4 group_sum_b[GROUP_INVOCATIONS];

// Sums a and b over the work group by halving (a fixed order); the sums are valid in invocation
// 0. Every invocation must call it (it holds barriers).
void reduce_over_group(vec4 a, vec4 b) {
    uint i = gl_LocalInvocationIndex;
    group_sum_a[i] = a;
    group_sum_b[i] = b;
    memoryBarrierShared();
    barrier();
    for (uint stride = GROUP_INVOCATIONS / 2u; stride > 0u; stride /= 2u) {
        if (i < stride) {
            group_sum_a[i] += group_sum_a[i + stride];
            group_sum_b[i] += group_sum_b[i + stride];
        }
        memoryBarrierShared();
        barrier();
    }
}

int report_base() {
    uvec3 g = gl_WorkGroupID, n = gl_NumWorkGroups;
    return int(g.x + n.x * (g.y + n.y * g.z)) * REPORT_STRIDE;
}

// Invocation 0, after reduce_over_group: the excess and band 0 of the state just written become
// the group's pending entry.
void set_pending(vec4 excess_and_band0) {
    int r = report_base();
    for (int ch = 0; ch < 3; ++ch) report[r + 8 + ch] = excess_and_band0[ch];
    report[r + 11] = excess_and_band0.w;
}

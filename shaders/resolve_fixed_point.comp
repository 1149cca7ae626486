#version 430
// Turns the fixed-point sums (fixed_point.glsl) back into floats, dropping the extra slots that
// some stages keep per coefficient (injection's "outside the grid" slot).
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer FixedPointCounters { uint counters[]; };
layout(std430, binding = 1) writeonly buffer Values { float values[]; };
uniform float quantum;
uniform int values_per_coefficient;
uniform int slots_per_coefficient;
uniform int coefficient_count;
uniform int first_group;
void main() {
    int index = (first_group + int(gl_WorkGroupID.x)) * 64 + int(gl_LocalInvocationID.x);
    if (index >= values_per_coefficient * coefficient_count) return;
    int coefficient = index / values_per_coefficient;
    uint slot = uint(coefficient * slots_per_coefficient + index % values_per_coefficient);
    double sum = double(int(counters[2u * slot + 1u])) * 4294967296.0 + double(counters[2u * slot]);
    values[index] = float(sum * double(quantum));
}

#version 430
// Irradiance of one LightVolume level at shading points with its own lookup (engine/probes_gpu.py
// volume_irradiance_gpu; lookup.volume_irradiance_cpu on the CPU): 'visible' with LOOKUP_VISIBLE,
// else 'offset' on the radiance SH9. Normals arrive normalised (zero for none); with LOOKUP_DOUBLE
// the points and normals are doubles (the CPU's float64 values) and so is the lookup's geometry.
layout(local_size_x = 64) in;
#ifdef LOOKUP_DOUBLE
layout(std430, binding = 0) readonly buffer Points { dvec4 point_data[]; };  // position, normal
#else
layout(std430, binding = 0) readonly buffer Points { vec4 point_data[]; };  // position, normal
#endif
layout(std430, binding = 1) writeonly buffer Result { vec4 result[]; };
#include "probe_lookup.glsl"
uniform int point_count;
uniform int first_group;
void main() {
    int index = (first_group + int(gl_WorkGroupID.x)) * 64 + int(gl_LocalInvocationID.x);
    if (index >= point_count) return;
    result[index] = vec4(lookup_irradiance(point_data[2 * index].xyz, point_data[2 * index + 1].xyz), 0.0);
}

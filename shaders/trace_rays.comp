#version 430
// Rays against the BVH (engine/probes_gpu.py trace_gpu: tests and diagnostics): one invocation per
// ray; the closest hit, or with ANY_HIT whether anything is hit.
layout(local_size_x = 64) in;
#include "bvh.glsl"
layout(std430, binding = 2) readonly buffer Rays { vec4 ray_data[]; };  // origin, direction
layout(std430, binding = 3) writeonly buffer Result { ivec2 result[]; };  // original index (-1), distance bits
uniform int ray_count;
uniform int first_group;
void main() {
    int index = (first_group + int(gl_WorkGroupID.x)) * 64 + int(gl_LocalInvocationID.x);
    if (index >= ray_count) return;
    vec3 o = ray_data[2 * index].xyz;
    vec3 d = ray_data[2 * index + 1].xyz;
#ifdef ANY_HIT
    bool hit = bvh_any(o, d, BVH_INFINITY);
    result[index] = ivec2(hit ? 0 : -1, floatBitsToInt(hit ? 0.0 : BVH_INFINITY));
#else
    float t;
    int tri = bvh_closest(o, d, BVH_INFINITY, t);
    result[index] = ivec2(tri >= 0 ? bvh_original_index(tri) : -1, floatBitsToInt(tri >= 0 ? t : BVH_INFINITY));
#endif
}

#version 430
// Geometry volume (engine/occlusion.py): one invocation per sub-triangle; its centroid's blocking
// SH goes into the corner cell that holds it.
layout(local_size_x = 64) in;
#include "fixed_point.glsl"
layout(std430, binding = 1) readonly buffer Triangles { vec4 triangle[]; };  // v0, v1 - v0, v2 - v0
layout(std430, binding = 2) readonly buffer Coefficients { vec4 coefficient[]; };  // 2 per triangle
layout(std430, binding = 3) readonly buffer FirstSample { uint first[]; };
layout(std430, binding = 4) readonly buffer Subdivisions { uint subdivisions[]; };
uniform int triangle_count;
uniform uint sample_count;
uniform int first_group;
uniform vec3 grid_origin;
uniform float cell_size;
uniform ivec3 corner_dims;
void main() {
    uint sample_index = uint(first_group + int(gl_WorkGroupID.x)) * 64u + gl_LocalInvocationID.x;
    if (sample_index >= sample_count) return;
    int lo = 0;
    int hi = triangle_count - 1;
    while (lo < hi) {  // the last triangle whose first sample is <= sample_index
        int mid = (lo + hi + 1) / 2;
        if (first[mid] <= sample_index) lo = mid; else hi = mid - 1;
    }
    int t = lo;
    int m = int(subdivisions[t]);
    int q = int(sample_index - first[t]);
    // Row i of the m x m subdivision starts at q = i (2m - i): see sub_triangle_barycentrics.
    int i = int(floor(float(m) - sqrt(float(m * m - q))));
    if ((i + 1) * (2 * m - i - 1) <= q) i += 1;
    if (i * (2 * m - i) > q) i -= 1;
    int r = q - i * (2 * m - i);
    int j = r / 2;
    float offset = (r % 2 == 0) ? 1.0 / 3.0 : 2.0 / 3.0;
    float u = (float(i) + offset) / float(m);
    float v = (float(j) + offset) / float(m);
    vec3 p = triangle[3 * t].xyz + u * triangle[3 * t + 1].xyz + v * triangle[3 * t + 2].xyz;
    ivec3 corner = ivec3(floor((p - grid_origin) / cell_size + 0.5));
    if (any(lessThan(corner, ivec3(0))) || any(greaterThanEqual(corner, corner_dims))) return;
    int corners = corner_dims.x * corner_dims.y * corner_dims.z;
    uint index = uint(corner.x + corner_dims.x * (corner.y + corner_dims.y * corner.z));
    vec4 low = coefficient[2 * t];
    vec4 high = coefficient[2 * t + 1];
    for (int k = 0; k < 4; ++k) add_fixed_point(uint(k * corners) + index, low[k]);
    add_fixed_point(uint(4 * corners) + index, high.x);
    add_fixed_point(uint(5 * corners) + index, high.y);
}

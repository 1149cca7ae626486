#version 430
// Geometry volume: one point per sub-triangle centroid (engine/occlusion.py), splatted with additive
// blending into the atlas texel of the corner cell that holds it.
layout(std430, binding = 0) readonly buffer Triangles { vec4 triangle[]; };  // v0, v1 - v0, v2 - v0
layout(std430, binding = 1) readonly buffer Coefficients { vec4 coefficient[]; };  // 2 per triangle
layout(std430, binding = 2) readonly buffer FirstSample { uint first[]; };
layout(std430, binding = 3) readonly buffer Subdivisions { uint subdivisions[]; };
uniform int triangle_count;
uniform uint first_sample;
uniform vec3 grid_origin;
uniform float cell_size;
uniform ivec3 corner_dims;
uniform int atlas_columns;
uniform ivec2 atlas_size;
flat out vec4 v_low;
flat out vec4 v_high;
void main() {
    uint sample_index = first_sample + uint(gl_VertexID);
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
    if (any(lessThan(corner, ivec3(0))) || any(greaterThanEqual(corner, corner_dims))) {
        gl_Position = vec4(2.0, 2.0, 2.0, 1.0);
        return;
    }
    ivec2 pixel = ivec2(corner.x + corner_dims.x * (corner.z % atlas_columns),
                        corner.y + corner_dims.y * (corner.z / atlas_columns));
    gl_Position = vec4((vec2(pixel) + 0.5) / vec2(atlas_size) * 2.0 - 1.0, 0.0, 1.0);
    gl_PointSize = 1.0;
    v_low = coefficient[2 * t];
    v_high = coefficient[2 * t + 1];
}

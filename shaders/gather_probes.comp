#version 430
// Transport 'rays', stage 'gather' (engine/probes_gpu.py gather_gpu; probes.py on the CPU): one
// invocation per probe traces its R directions against the BVH (bvh.glsl), shades each hit and
// accumulates the probe's incident radiance SH9 in registers.
//   - A ray meeting a surface closer than on_surface is traced again from 2 on_surface along
//     itself, the distance counted from the probe (probes.hit_radiance).
//   - At a hit: n = the triangle's unit normal turned towards the probe, p = o + t d, and the
//     shadow rays leave from p + n scale 2^-16 (rays.offset_origin: every hit lies inside the
//     scene's bounds, so the larger of |p| and the scene's largest coordinate is the latter).
//   - First bounce: radiance = (albedo / pi) sum_s E_s (n.l_s) V_s over the suns with n.l_s > 0,
//     V_s from an any-hit shadow ray towards the sun; a black surface traces none. With
//     FURTHER_BOUNCE: (albedo / pi) E_prev, E_prev the previous bounce's volume read at the
//     shadow-ray start (probe_lookup.glsl), no shadow rays; with LATTICE_BOUNCE E_prev is read
//     from the lattice of the triangle hit where it has one. float32 throughout, as the CPU.
//   - L_lm += radiance Y_lm(w) 4 pi / R: the weighted basis comes with each direction.
// Result: 32 words per probe: the SH (3 colours x 9, sh.SH9_ORDER) as float bits, then the shadow
// rays traced and the rays traced again. With RECORD_RAYS (tests) each ray also writes what it hit.
layout(local_size_x = 64) in;
#include "bvh.glsl"
layout(std430, binding = 2) readonly buffer Albedo { float albedo[]; };  // (T, 3), original order
// 2 per sun: (towards the sun, 0), (irradiance RGB, 0); then 3 per direction of each set:
// (direction xyz, basis 0), (basis 1-4), (basis 5-8).
layout(std430, binding = 3) readonly buffer RaySets { vec4 ray_sets[]; };
layout(std430, binding = 4) readonly buffer Probes { ivec4 probes[]; };  // centre xyz (float bits), set
layout(std430, binding = 5) writeonly buffer Result { uint result[]; };
#ifdef FURTHER_BOUNCE
#include "probe_lookup.glsl"
#endif
#ifdef LATTICE_BOUNCE
// The previous bounce's light on a lattice over each triangle (surface_light.py): per original
// triangle (its first vertex or -1, m), then per vertex the front irradiance RGB, then the back.
layout(std430, binding = 9) readonly buffer Lattice { int lattice[]; };
uniform int lattice_triangles;  // T: the vertices' light starts at word 2 T
uniform int lattice_vertices;  // V: the back side's light starts V x 3 words after the front's

int lattice_index(int a, int b, int m) { return a * (m + 1) - a * (a - 1) / 2 + b; }

vec3 lattice_light(int vertex, bool front) {
    int word = 2 * lattice_triangles + 3 * (front ? vertex : lattice_vertices + vertex);
    return vec3(intBitsToFloat(lattice[word]), intBitsToFloat(lattice[word + 1]), intBitsToFloat(lattice[word + 2]));
}

// surface_light.hit_irradiance for a hit at p on sorted triangle `tri`: false where the triangle
// has no lattice (the caller looks the point up itself). The barycentrics (u, v) along
// (v1 - v0, v2 - v0) are solved from p (bvh.glsl stores v0, v0 - v1, v2 - v0).
bool lattice_irradiance(int tri, vec3 p, bool front, out vec3 e) {
    int original = bvh_original_index(tri);
    int first = lattice[2 * original];
    int m = lattice[2 * original + 1];
    if (first < 0) return false;
    vec3 v0 = intBitsToFloat(bvh_triangles[4 * tri].xyz);
    vec3 a = -intBitsToFloat(bvh_triangles[4 * tri + 1].xyz);
    vec3 b = intBitsToFloat(bvh_triangles[4 * tri + 2].xyz);
    vec3 n = cross(a, b);
    vec3 q = p - v0;
    float inv = 1.0 / dot(n, n);
    float fu = float(m) * dot(cross(q, b), n) * inv;
    float fv = float(m) * dot(cross(a, q), n) * inv;
    int i = clamp(int(floor(fu)), 0, m - 1);
    int j = clamp(int(floor(fv)), 0, m - 1 - i);
    float da = clamp(fu - float(i), 0.0, 1.0), db = clamp(fv - float(j), 0.0, 1.0);
    bool down = da + db > 1.0 && i + j < m - 1;
    vec3 w = down ? vec3(da + db - 1.0, 1.0 - db, 1.0 - da) : vec3(clamp(1.0 - da - db, 0.0, 1.0), da, db);
    w /= (w.x + w.y + w.z);
    int c0 = first + (down ? lattice_index(i + 1, j + 1, m) : lattice_index(i, j, m));
    int c1 = first + lattice_index(i + 1, j, m);
    int c2 = first + lattice_index(i, j + 1, m);
    e = w.x * lattice_light(c0, front) + w.y * lattice_light(c1, front) + w.z * lattice_light(c2, front);
    return true;
}
#endif
#ifdef RECORD_RAYS
// 2 per ray: (original triangle or -1, distance bits, retraced, shadow-ray visibility bits), (radiance RGB bits, 0).
layout(std430, binding = 8) writeonly buffer Record { ivec4 record[]; };
#endif
uniform int first_probe;
uniform int probe_end;
uniform int rays;
uniform int sun_count;
uniform float scale;  // largest |coordinate| of the scene's bounds
uniform float on_surface;  // probes.ON_SURFACE cells, in metres
const float INV_PI = 0.31830988618379067;  // float32(1 / pi), as probes.hit_radiance

void main() {
    int probe = first_probe + int(gl_GlobalInvocationID.x);
    if (probe >= probe_end) return;
    ivec4 entry = probes[probe];
    vec3 origin = intBitsToFloat(entry.xyz);
    int first_direction = 2 * sun_count + 3 * entry.w * rays;
    vec3 sh[9];
    for (int j = 0; j < 9; ++j) sh[j] = vec3(0.0);
    uint shadow_rays = 0u, retraced = 0u;
    for (int r = 0; r < rays; ++r) {
        vec4 q0 = ray_sets[first_direction + 3 * r];
        vec4 q1 = ray_sets[first_direction + 3 * r + 1];
        vec4 q2 = ray_sets[first_direction + 3 * r + 2];
        vec3 d = q0.xyz;
        float t;
        int tri = bvh_closest(origin, d, BVH_INFINITY, t);
        bool again = tri >= 0 && t < on_surface;
        if (again) {
            // Started on a surface: trace on from just past it.
            precise vec3 past = origin + d * (2.0 * on_surface);
            float t2;
            tri = bvh_closest(past, d, BVH_INFINITY, t2);
            t = t2 + 2.0 * on_surface;
            retraced += 1u;
        }
        vec3 radiance = vec3(0.0);
        uint visible_bits = 0u;
        if (tri >= 0) {
            vec3 n = bvh_normal(tri);
            if (dot(n, d) > 0.0) n = -n;  // towards the probe
            precise vec3 start = origin + d * t + n * (scale * exp2(-16.0));
            int original = bvh_original_index(tri);
            vec3 reflectance = vec3(albedo[3 * original], albedo[3 * original + 1], albedo[3 * original + 2]) * INV_PI;
#ifdef FURTHER_BOUNCE
#ifdef LATTICE_BOUNCE
            vec3 e_lattice;
            bool front = dot(bvh_normal(tri), d) <= 0.0;  // the ray meets the winding normal's side
            if (lattice_irradiance(tri, origin + d * t, front, e_lattice)) {
                radiance = reflectance * e_lattice;
            } else {
                radiance = reflectance * lookup_irradiance(start, normalize(n));
            }
#else
            radiance = reflectance * lookup_irradiance(start, normalize(n));
#endif
#else
            bool reflects = any(greaterThan(reflectance, vec3(0.0)));
            vec3 e = vec3(0.0);
            for (int s = 0; s < sun_count; ++s) {
                vec3 towards = ray_sets[2 * s].xyz;
                float cosine = dot(n, towards);
                if (cosine > 0.0 && reflects) {
                    shadow_rays += 1u;
                    if (!bvh_any(start, towards, BVH_INFINITY)) {
                        e += cosine * ray_sets[2 * s + 1].xyz;
                        visible_bits |= 1u << uint(min(s, 31));
                    }
                }
            }
            radiance = reflectance * e;
#endif
        }
#ifdef RECORD_RAYS
        int ray = probe * rays + r;
        record[2 * ray] = ivec4(tri >= 0 ? bvh_original_index(tri) : -1, floatBitsToInt(tri >= 0 ? t : BVH_INFINITY),
                                again ? 1 : 0, int(visible_bits));
        record[2 * ray + 1] = ivec4(floatBitsToInt(radiance), 0);
#endif
        sh[0] += radiance * q0.w;
        sh[1] += radiance * q1.x;
        sh[2] += radiance * q1.y;
        sh[3] += radiance * q1.z;
        sh[4] += radiance * q1.w;
        sh[5] += radiance * q2.x;
        sh[6] += radiance * q2.y;
        sh[7] += radiance * q2.z;
        sh[8] += radiance * q2.w;
    }
    int base = 32 * probe;
    for (int j = 0; j < 9; ++j) {
        result[base + j] = floatBitsToUint(sh[j].r);
        result[base + 9 + j] = floatBitsToUint(sh[j].g);
        result[base + 18 + j] = floatBitsToUint(sh[j].b);
    }
    result[base + 27] = shadow_rays;
    result[base + 28] = retraced;
}

// Rays against the scene's triangles through the BVH of engine/bvh.py (its docstring gives the
// layout). Shared by gather_probes.comp and trace_rays.comp; declares bindings 0 (nodes) and 1
// (triangles). Integers are stored as their bits, so both buffers are read as ivec4 and the
// floats turned back with intBitsToFloat (never the other way: no float load sees an integer).
//
// The triangle test is Embree's Moeller-Trumbore variant (the CPU backend's ray engine): the same
// precomputed edges e1 = v0 - v1, e2 = v2 - v0 and Ng = e2 x e1, the same edge and depth tests
// (t in (0, tfar], a zero determinant never hits), so both backends decide a ray the same way but
// where float rounding differs, i.e. at a triangle's edge.
layout(std430, binding = 0) readonly buffer BvhNodes { ivec4 bvh_nodes[]; };  // 4 per inner node
layout(std430, binding = 1) readonly buffer BvhTriangles { ivec4 bvh_triangles[]; };  // 4 per triangle

const int BVH_STACK = 64;  // bvh.MAX_DEPTH: the tree is never deeper
const float BVH_INFINITY = uintBitsToFloat(0x7F800000u);

// 1 / d with zero components replaced by a tiny value of the same sign (+ for zero): the slab
// test then sees huge finite products, never 0 * inf.
vec3 bvh_inverse(vec3 d) {
    vec3 magnitude = max(abs(d), vec3(1e-30));
    return mix(vec3(1.0), vec3(-1.0), lessThan(d, vec3(0.0))) / magnitude;
}

// Whether the ray meets the box within [0, tfar]; entry: where it enters (0 if it starts inside).
bool bvh_box(ivec4 lo_word, ivec4 hi_word, vec3 o, vec3 inv, float tfar, out float entry) {
    vec3 a = (intBitsToFloat(lo_word.xyz) - o) * inv;
    vec3 b = (intBitsToFloat(hi_word.xyz) - o) * inv;
    vec3 near = min(a, b), far = max(a, b);
    entry = max(max(near.x, near.y), max(near.z, 0.0));
    float leave = min(min(far.x, far.y), min(far.z, tfar));
    return entry <= leave;
}

// Embree's test of ray (o, d) against triangle `tri` (sorted index): t in (0, tfar].
bool bvh_triangle(int tri, vec3 o, vec3 d, float tfar, out float t) {
    vec3 v0 = intBitsToFloat(bvh_triangles[4 * tri].xyz);
    vec3 e1 = intBitsToFloat(bvh_triangles[4 * tri + 1].xyz);
    vec3 e2 = intBitsToFloat(bvh_triangles[4 * tri + 2].xyz);
    vec3 ng = intBitsToFloat(bvh_triangles[4 * tri + 3].xyz);
    vec3 c = v0 - o;
    vec3 r = cross(c, d);
    float den = dot(ng, d);
    float absden = abs(den);
    float s = (den < 0.0) ? -1.0 : 1.0;
    float u = dot(r, e2) * s;
    float v = dot(r, e1) * s;
    if (den == 0.0 || u < 0.0 || v < 0.0 || u + v > absden) return false;
    float T = dot(ng, c) * s;
    if (!(T > 0.0) || T > absden * tfar) return false;
    t = T / absden;
    return true;
}

// The closest hit within (0, tfar]: the sorted triangle index (-1 for none) and its distance.
int bvh_closest(vec3 o, vec3 d, float tfar, out float t_hit) {
    vec3 inv = bvh_inverse(d);
    int hit = -1;
    float best = tfar;
    int stack_node[BVH_STACK];
    float stack_entry[BVH_STACK];
    int sp = 0;
    int node = 0;
    while (true) {
        ivec4 l0 = bvh_nodes[4 * node], l1 = bvh_nodes[4 * node + 1];
        ivec4 r0 = bvh_nodes[4 * node + 2], r1 = bvh_nodes[4 * node + 3];
        float tl = 0.0, tr = 0.0;
        bool hl = l1.w >= 0 && bvh_box(l0, l1, o, inv, best, tl);
        bool hr = r1.w >= 0 && bvh_box(r0, r1, o, inv, best, tr);
        if (hl && l1.w > 0) {
            for (int i = l0.w; i < l0.w + l1.w; ++i) {
                float t;
                if (bvh_triangle(i, o, d, best, t)) { best = t; hit = i; }
            }
            hl = false;
        }
        if (hr && r1.w > 0) {
            for (int i = r0.w; i < r0.w + r1.w; ++i) {
                float t;
                if (bvh_triangle(i, o, d, best, t)) { best = t; hit = i; }
            }
            hr = false;
        }
        hl = hl && tl <= best;
        hr = hr && tr <= best;
        if (hl && hr) {
            bool left_first = tl <= tr;
            stack_node[sp] = left_first ? r0.w : l0.w;
            stack_entry[sp] = left_first ? tr : tl;
            ++sp;
            node = left_first ? l0.w : r0.w;
        } else if (hl) {
            node = l0.w;
        } else if (hr) {
            node = r0.w;
        } else {
            bool found = false;
            while (sp > 0) {
                --sp;
                if (stack_entry[sp] <= best) { node = stack_node[sp]; found = true; break; }
            }
            if (!found) break;
        }
    }
    t_hit = best;
    return hit;
}

// Whether anything lies on the ray within (0, tfar] (the first hit found ends the search).
bool bvh_any(vec3 o, vec3 d, float tfar) {
    vec3 inv = bvh_inverse(d);
    int stack_node[BVH_STACK];
    int sp = 0;
    int node = 0;
    while (true) {
        ivec4 l0 = bvh_nodes[4 * node], l1 = bvh_nodes[4 * node + 1];
        ivec4 r0 = bvh_nodes[4 * node + 2], r1 = bvh_nodes[4 * node + 3];
        float tl, tr, t;
        bool hl = l1.w >= 0 && bvh_box(l0, l1, o, inv, tfar, tl);
        bool hr = r1.w >= 0 && bvh_box(r0, r1, o, inv, tfar, tr);
        if (hl && l1.w > 0) {
            for (int i = l0.w; i < l0.w + l1.w; ++i) {
                if (bvh_triangle(i, o, d, tfar, t)) return true;
            }
            hl = false;
        }
        if (hr && r1.w > 0) {
            for (int i = r0.w; i < r0.w + r1.w; ++i) {
                if (bvh_triangle(i, o, d, tfar, t)) return true;
            }
            hr = false;
        }
        if (hl && hr) {
            stack_node[sp++] = r0.w;
            node = l0.w;
        } else if (hl) {
            node = l0.w;
        } else if (hr) {
            node = r0.w;
        } else {
            if (sp == 0) break;
            node = stack_node[--sp];
        }
    }
    return false;
}

// A hit's original triangle index and unit geometric normal (rays.py's, not turned to the ray).
int bvh_original_index(int tri) { return bvh_triangles[4 * tri].w; }
vec3 bvh_normal(int tri) {
    return intBitsToFloat(ivec3(bvh_triangles[4 * tri + 1].w, bvh_triangles[4 * tri + 2].w, bvh_triangles[4 * tri + 3].w));
}

#version 430
// Transmittance of the interior faces normal to one axis: mean blocking SH of the face's 4 corners,
// evaluated towards the 5 target faces of a positive-direction propagation (engine/occlusion.py).
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
layout(std430, binding = 0) readonly buffer Blocking { float blocking[]; };  // (6, nz+1, ny+1, nx+1)
layout(std430, binding = 1) writeonly buffer Transmittance { float transmittance[]; };  // (5, faces)
uniform ivec3 grid_dims;
uniform int axis;
uniform float face_basis[30];  // 5 directions x 6 band 0+2 basis values
void main() {
    ivec3 face_dims = grid_dims;
    face_dims[axis] -= 1;
    ivec3 f = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(f, face_dims))) return;
    ivec3 cdims = grid_dims + 1;
    int corners = cdims.x * cdims.y * cdims.z;
    ivec3 base = f;
    base[axis] += 1;  // interior face i lies on corner plane i + 1
    ivec3 step_a = ivec3(0);
    ivec3 step_b = ivec3(0);
    step_a[(axis + 1) % 3] = 1;
    step_b[(axis + 2) % 3] = 1;
    float mean_sh[6];
    for (int k = 0; k < 6; ++k) mean_sh[k] = 0.0;
    for (int s = 0; s < 4; ++s) {
        ivec3 c = base + step_a * (s & 1) + step_b * (s >> 1);
        int index = c.x + cdims.x * (c.y + cdims.y * c.z);
        for (int k = 0; k < 6; ++k) mean_sh[k] += 0.25 * blocking[k * corners + index];
    }
    int count = face_dims.x * face_dims.y * face_dims.z;
    int face_index = f.x + face_dims.x * (f.y + face_dims.y * f.z);
    for (int t = 0; t < 5; ++t) {
        float b = 0.0;
        for (int k = 0; k < 6; ++k) b += face_basis[t * 6 + k] * mean_sh[k];
        transmittance[t * count + face_index] = 1.0 - clamp(b, 0.0, 1.0);
    }
}

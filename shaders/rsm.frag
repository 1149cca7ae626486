#version 430
in vec3 v_world;
flat in vec3 v_normal;
flat in vec3 v_flux;
layout(location = 0) out vec4 out_position;  // xyz world metres, w = 1 where a surface is seen
layout(location = 1) out vec4 out_normal;    // unit normal facing the sun
layout(location = 2) out vec4 out_flux;      // reflected flux in watts (RGB)
void main() {
    out_position = vec4(v_world, 1.0);
    out_normal = vec4(v_normal, 0.0);
    out_flux = vec4(v_flux, 0.0);
}

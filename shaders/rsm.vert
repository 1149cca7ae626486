#version 430
// Reflective shadow map: the vertices arrive already projected and snapped (engine/rsm.py), so this
// stage only passes them through. Plane point, normal and flux are per triangle (flat).
in vec2 in_ndc;
in float in_depth;
in vec3 in_plane_point;
in vec3 in_normal;
in vec3 in_flux;
flat out vec3 v_plane_point;
flat out vec3 v_normal;
flat out vec3 v_flux;
void main() {
    v_plane_point = in_plane_point;
    v_normal = in_normal;
    v_flux = in_flux;
    gl_Position = vec4(in_ndc, in_depth, 1.0);
}

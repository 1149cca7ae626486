#version 430
// The world position seen at this texel centre is where the sun ray through it meets the
// triangle's plane (engine/rsm.py texel_world_positions computes the same on the CPU).
flat in vec3 v_plane_point;
flat in vec3 v_normal;
flat in vec3 v_flux;
uniform vec3 map_corner;   // world point at the map's lower-left corner, depth 0
uniform vec3 texel_right;  // one texel along the map's x axis, in world metres
uniform vec3 texel_up;     // one texel along the map's y axis
uniform vec3 sun_forward;  // the sun's travel direction
layout(location = 0) out vec4 out_position;  // xyz world metres, w = 1 where a surface is seen
layout(location = 1) out vec4 out_normal;    // unit normal facing the sun
layout(location = 2) out vec4 out_flux;      // reflected flux in watts (RGB)
void main() {
    vec3 lateral = map_corner + gl_FragCoord.x * texel_right + gl_FragCoord.y * texel_up;
    float along = dot(v_normal, v_plane_point - lateral) / dot(v_normal, sun_forward);
    out_position = vec4(lateral + along * sun_forward, 1.0);
    out_normal = vec4(v_normal, 0.0);
    out_flux = vec4(v_flux, 0.0);
}

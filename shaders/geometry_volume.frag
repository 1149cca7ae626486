#version 430
flat in vec4 v_low;
flat in vec4 v_high;
layout(location = 0) out vec4 out_low;   // blocking SH coefficients 0-3
layout(location = 1) out vec4 out_high;  // coefficients 4-5 (z, w unused)
void main() {
    out_low = v_low;
    out_high = v_high;
}

#version 430
flat in vec4 v_red;
flat in vec4 v_green;
flat in vec4 v_blue;
layout(location = 0) out vec4 out_red;
layout(location = 1) out vec4 out_green;
layout(location = 2) out vec4 out_blue;
void main() {
    out_red = v_red;
    out_green = v_green;
    out_blue = v_blue;
}

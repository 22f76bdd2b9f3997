#version 330 core
#include "display.glsl"
// Linear radiance to the window: times the exposure, then the display
// transform of save_png (display.glsl).  flip_y: the image is a GL
// framebuffer (bottom row first).
uniform sampler2D image;
uniform float exposure;
uniform int tonemap;  // 1: filmic, 0: none
uniform float knee;   // the logarithmic shoulder (tonemap.shoulder; 0: none)
uniform float slope;
uniform bool flip_y;
in vec2 uv;
out vec4 colour;
void main()
{
    vec2 at = flip_y ? vec2(uv.x, 1.0 - uv.y) : uv;
    colour = vec4(display_transform(texture(image, at).rgb * exposure, tonemap, knee, slope), 1.0);
}

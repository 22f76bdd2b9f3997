#version 330 core
// Linear radiance to the display: times the exposure, clipped to [0, 1],
// then the sRGB transfer function (IEC 61966-2-1), as save_png encodes
// files.  flip_y: the image is a GL framebuffer (bottom row first).
uniform sampler2D image;
uniform float exposure;
uniform bool flip_y;
in vec2 uv;
out vec4 colour;
void main()
{
    vec2 at = flip_y ? vec2(uv.x, 1.0 - uv.y) : uv;
    vec3 x = clamp(texture(image, at).rgb * exposure, 0.0, 1.0);
    vec3 v = mix(x * 12.92, 1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, x));
    colour = vec4(v, 1.0);
}

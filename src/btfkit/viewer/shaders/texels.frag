#version 330 core
#include "material.glsl"
// The cube value of texel (row, col) = (y, x) of the framebuffer for the
// per-texel directions in wi_map / wr_map: the exactness hook that compares
// the shader model with btfkit.reflectance and btfkit.viewer.residual.
// texelFetch reads each texel unfiltered, so no interpolation enters the
// comparison.

uniform sampler2D wi_map;
uniform sampler2D wr_map;

out vec4 btf;

void main()
{
    ivec2 texel = ivec2(gl_FragCoord.xy);
    vec3 wi = texelFetch(wi_map, texel, 0).xyz;
    vec3 wr = texelFetch(wr_map, texel, 0).xyz;
    btf = vec4(material_value(texel_at(texel), wi, wr), 1.0);
}

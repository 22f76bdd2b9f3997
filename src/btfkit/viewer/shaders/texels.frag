#version 330 core
#include "material.glsl"
// The cube value of texel (row, col) = (y, x) of the framebuffer for the
// per-texel directions in wi_map / wr_map: the exactness hook that compares
// the shader model with btfkit.reflectance and btfkit.viewer.residual.
// texelFetch reads each texel unfiltered, so no interpolation enters the
// comparison; with at_uv the material is read instead at the texture
// coordinate in uv_map, through the material's own filtering (texel_at_uv,
// as the mesh shader reads it).

uniform sampler2D wi_map;
uniform sampler2D wr_map;
uniform sampler2D uv_map;
uniform bool at_uv;

out vec4 btf;

void main()
{
    ivec2 texel = ivec2(gl_FragCoord.xy);
    vec3 wi = texelFetch(wi_map, texel, 0).xyz;
    vec3 wr = texelFetch(wr_map, texel, 0).xyz;
    Texel t = at_uv ? texel_at_uv(texelFetch(uv_map, texel, 0).xy) : texel_at(texel);
    btf = vec4(material_value(t, wi, wr), 1.0);
}

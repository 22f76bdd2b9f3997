#version 330 core
#include "lafortune.glsl"
// The BTF value of texel (row, col) = (y, x) of the framebuffer for the
// per-texel directions in wi_map / wr_map: the exactness hook that compares
// the shader model with btfkit.reflectance.  texelFetch reads each texel
// unfiltered, so no interpolation enters the comparison.

uniform sampler2D rho_d_map;
uniform sampler2D rho_s_map;
uniform sampler2DArray lobe_maps;  // layer j: (C_x, C_y, C_z, n) of lobe j
uniform sampler2D wi_map;
uniform sampler2D wr_map;
uniform int n_lobes;
uniform bool cos_included;

out vec4 btf;

void main()
{
    ivec2 texel = ivec2(gl_FragCoord.xy);
    vec3 wi = texelFetch(wi_map, texel, 0).xyz;
    vec3 wr = texelFetch(wr_map, texel, 0).xyz;
    vec4 lobes[LAF_MAX_LOBES];
    for (int j = 0; j < LAF_MAX_LOBES; ++j) {
        // layers past n_lobes may not exist; laf_brdf never reads them
        lobes[j] = j < n_lobes ? texelFetch(lobe_maps, ivec3(texel, j), 0) : vec4(0.0);
    }
    vec3 f_r = laf_brdf(texelFetch(rho_d_map, texel, 0).rgb,
                        texelFetch(rho_s_map, texel, 0).rgb,
                        lobes, n_lobes, wi, wr);
    btf = vec4(laf_btf(f_r, wi, cos_included), 1.0);
}

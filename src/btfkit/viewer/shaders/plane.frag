#version 330 core
#include "lafortune.glsl"
// Radiance-like BTF value of the plane under one distant directional light:
// the view direction runs from each surface point to the eye, the light
// direction is the same everywhere, and the result is scaled by the
// irradiance the light gives at normal incidence.

uniform sampler2D rho_d_map;
uniform sampler2D rho_s_map;
uniform sampler2DArray lobe_maps;  // layer j: (C_x, C_y, C_z, n) of lobe j
uniform int n_lobes;
uniform vec3 eye;         // camera centre, sample frame
uniform vec3 light_dir;   // unit vector towards the light
uniform vec3 irradiance;  // per channel, at normal incidence

in vec3 surface_point;
in vec2 uv;

out vec4 colour;

void main()
{
    vec3 wr = normalize(eye - surface_point);
    vec4 lobes[LAF_MAX_LOBES];
    for (int j = 0; j < LAF_MAX_LOBES; ++j) {
        lobes[j] = j < n_lobes ? texture(lobe_maps, vec3(uv, float(j))) : vec4(0.0);
    }
    vec3 f_r = laf_brdf(texture(rho_d_map, uv).rgb, texture(rho_s_map, uv).rgb,
                        lobes, n_lobes, light_dir, wr);
    colour = vec4(laf_btf(f_r, light_dir, true) * irradiance, 1.0);
}

#include "lafortune.glsl"
#include "residual.glsl"
// One fitted material: float16 parameter maps (lobes and residual weights
// in array textures) and its cube value for given sample-frame directions,
//
//   cube = a * f_r + h * s.H,   a = cos_included ? max(0, w_i.z) : 1,
//   h = cos_included ? (w_i.z > 0) : 1
//
// (docs/fitting.md): the residual is in the cube's units and, like the
// measurement, no light arrives from below the horizon.

uniform sampler2D rho_d_map;
uniform sampler2D rho_s_map;
uniform sampler2DArray lobe_maps;      // layer j: (C_x, C_y, C_z, n) of lobe j
uniform sampler2DArray residual_maps;  // s, see residual_value
uniform int n_lobes;
uniform bool cos_included;

struct Texel {
    vec3 rho_d;
    vec3 rho_s;
    vec4 lobes[LAF_MAX_LOBES];
    vec4 s[VIEWER_MAX_RESIDUAL_LAYERS];
};

// Filtered parameters at texture coordinate uv (the sampler's filter).
Texel texel_at_uv(vec2 uv)
{
    Texel t;
    t.rho_d = texture(rho_d_map, uv).rgb;
    t.rho_s = texture(rho_s_map, uv).rgb;
    for (int j = 0; j < LAF_MAX_LOBES; ++j) {
        // layers past n_lobes may not exist; laf_brdf never reads them
        t.lobes[j] = j < n_lobes ? texture(lobe_maps, vec3(uv, float(j))) : vec4(0.0);
    }
    for (int i = 0; i < VIEWER_MAX_RESIDUAL_LAYERS; ++i) {
        t.s[i] = i < residual_layers
            ? texture(residual_maps, vec3(uv, float(i))) : vec4(0.0);
    }
    return t;
}

// One texel's own parameters, unfiltered.
Texel texel_at(ivec2 texel)
{
    Texel t;
    t.rho_d = texelFetch(rho_d_map, texel, 0).rgb;
    t.rho_s = texelFetch(rho_s_map, texel, 0).rgb;
    for (int j = 0; j < LAF_MAX_LOBES; ++j) {
        t.lobes[j] = j < n_lobes ? texelFetch(lobe_maps, ivec3(texel, j), 0) : vec4(0.0);
    }
    for (int i = 0; i < VIEWER_MAX_RESIDUAL_LAYERS; ++i) {
        t.s[i] = i < residual_layers
            ? texelFetch(residual_maps, ivec3(texel, i), 0) : vec4(0.0);
    }
    return t;
}

// The cube's value (see above) for directions in the sample frame.
vec3 material_value(Texel t, vec3 wi, vec3 wr)
{
    vec3 f_r = laf_brdf(t.rho_d, t.rho_s, t.lobes, n_lobes, wi, wr);
    vec3 value = laf_btf(f_r, wi, cos_included);
    if (residual_groups > 0 && (!cos_included || wi.z > 0.0)) {
        value += residual_value(t.s, wi, wr);
    }
    return value;
}

// What a renderer adds per light: the irradiance-normalised radiance,
// i.e. the cube value with max(0, cos theta_i) applied once.
vec3 material_radiance(Texel t, vec3 wi, vec3 wr)
{
    vec3 value = material_value(t, wi, wr);
    return cos_included ? value : value * max(wi.z, 0.0);
}

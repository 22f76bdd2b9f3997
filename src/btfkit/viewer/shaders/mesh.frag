#version 330 core
#include "material.glsl"
// The material on a mesh: per fragment the tangent frame (t, w n x t, n)
// is the sample frame, the light and view directions are expressed in it,
// and the cube value is summed over the lights plus a uniform environment.
//
// light_position[i]: w = 0, xyz the unit direction towards a distant light
// and light_power[i] its irradiance at normal incidence; w = 1, xyz a point
// light's position and light_power[i] its intensity I, irradiance I / d^2.
// The environment of radiance `ambient` reflects as pi rho_d ambient (the
// diffuse term's hemispherical integral; the lobes are left out).

uniform vec3 eye;
uniform int n_lights;
uniform vec4 light_position[VIEWER_MAX_LIGHTS];
uniform vec3 light_power[VIEWER_MAX_LIGHTS];
uniform vec3 ambient;
uniform vec2 tile_size_m;  // one copy of the map: cols * pitch, rows * pitch
uniform float tiling;      // copies per tile_size_m (1: physical scale)
uniform float exposure;

in vec3 world_position;
in vec3 world_normal;
in vec4 world_tangent;
in vec2 surface_m;

out vec4 colour;

// Light i's contribution at the fragment.
vec3 light_term(int i, Texel texel, vec3 wr, mat3 frame, DirectionWeights view)
{
    vec3 to_light = light_position[i].xyz - light_position[i].w * world_position;
    float d2 = dot(to_light, to_light);
    vec3 wi = (to_light * inversesqrt(d2)) * frame;
    vec3 irradiance = light_position[i].w > 0.0 ? light_power[i] / d2 : light_power[i];
    return irradiance * material_radiance(texel, wi, wr, view);
}

void main()
{
    vec3 n = normalize(world_normal);
    vec3 t = normalize(world_tangent.xyz - n * dot(n, world_tangent.xyz));
    mat3 frame = mat3(t, world_tangent.w * cross(n, t), n);  // sample -> world
    vec3 wr = normalize(eye - world_position) * frame;       // world -> sample
    Texel texel = texel_at_uv(surface_m * tiling / tile_size_m);
    DirectionWeights view = material_view(wr);
    vec3 total = VIEWER_PI * texel.rho_d * ambient;
#if VIEWER_END_TESTED_LOOPS
    // the test at the end: llvmpipe would run a masked pass past the last
    // light (render.viewer_defines)
    if (n_lights > 0) {
        int i = 0;
        do {
            total += light_term(i, texel, wr, frame, view);
        } while (++i < min(n_lights, VIEWER_MAX_LIGHTS));
    }
#else
    for (int i = 0; i < VIEWER_MAX_LIGHTS; ++i) {
        if (i >= n_lights) {
            break;
        }
        total += light_term(i, texel, wr, frame, view);
    }
#endif
    colour = vec4(total * exposure, 1.0);
}

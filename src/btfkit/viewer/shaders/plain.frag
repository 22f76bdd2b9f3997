#version 330 core
// Baseline for the benchmark: the diffuse map, bilinearly filtered, under
// the same lights with a Lambert term (one texture read per fragment).

uniform sampler2D rho_d_map;
uniform vec3 eye;
uniform int n_lights;
uniform vec4 light_position[VIEWER_MAX_LIGHTS];
uniform vec3 light_power[VIEWER_MAX_LIGHTS];
uniform vec3 ambient;
uniform vec2 tile_size_m;
uniform float tiling;
uniform float exposure;

in vec3 world_position;
in vec3 world_normal;
in vec4 world_tangent;
in vec2 surface_m;

out vec4 colour;

// Light i's Lambert term.
vec3 light_term(int i, vec3 rho, vec3 n)
{
    vec3 to_light = light_position[i].xyz - light_position[i].w * world_position;
    float d2 = dot(to_light, to_light);
    vec3 irradiance = light_position[i].w > 0.0 ? light_power[i] / d2 : light_power[i];
    return irradiance * rho * max(dot(n, to_light * inversesqrt(d2)), 0.0);
}

void main()
{
    vec3 n = normalize(world_normal);
    vec3 rho = texture(rho_d_map, surface_m * tiling / tile_size_m).rgb;
    vec3 total = VIEWER_PI * rho * ambient;
    // the light loop as mesh.frag's
#if VIEWER_END_TESTED_LOOPS
    if (n_lights > 0) {
        int i = 0;
        do {
            total += light_term(i, rho, n);
        } while (++i < min(n_lights, VIEWER_MAX_LIGHTS));
    }
#else
    for (int i = 0; i < VIEWER_MAX_LIGHTS; ++i) {
        if (i >= n_lights) {
            break;
        }
        total += light_term(i, rho, n);
    }
#endif
    colour = vec4(total * exposure, 1.0);
}

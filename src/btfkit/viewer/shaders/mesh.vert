#version 330 core
// A mesh in world coordinates (metres), rotated by `model` (a turntable),
// seen through world_to_clip.  The tangent frame travels with the normal.

uniform mat4 world_to_clip;
uniform mat4 model;

in vec3 position;
in vec3 normal;
in vec4 tangent;   // xyz along +u, w = handedness of the bitangent
in vec2 uv_m;      // texture coordinates in metres

out vec3 world_position;
out vec3 world_normal;
out vec4 world_tangent;
out vec2 surface_m;

void main()
{
    vec4 p = model * vec4(position, 1.0);
    mat3 rotation = mat3(model);
    world_position = p.xyz;
    world_normal = rotation * normal;
    world_tangent = vec4(rotation * tangent.xyz, tangent.w);
    surface_m = uv_m;
    gl_Position = world_to_clip * p;
}

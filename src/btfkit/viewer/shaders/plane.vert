#version 330 core
// The sample as a plane z = 0 of the sample frame (metres), seen through
// world_to_clip; texture coordinates are affine in the position, so
// perspective-correct interpolation reproduces them exactly.

uniform mat4 world_to_clip;

in vec2 position;  // sample-frame (x, y)
in vec2 texcoord;  // (u, v): u along columns, v along rows

out vec3 surface_point;
out vec2 uv;

void main()
{
    surface_point = vec3(position, 0.0);
    uv = texcoord;
    gl_Position = world_to_clip * vec4(position, 0.0, 1.0);
}

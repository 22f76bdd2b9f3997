#version 330 core
// An image in the rectangle `rect` = (x0, y0, x1, y1) of clip space,
// texture row 0 at the top.
uniform vec4 rect;
out vec2 uv;
void main()
{
    vec2 corner = vec2(float(gl_VertexID & 1), float((gl_VertexID >> 1) & 1));
    uv = vec2(corner.x, 1.0 - corner.y);
    gl_Position = vec4(mix(rect.xy, rect.zw, corner), 0.0, 1.0);
}

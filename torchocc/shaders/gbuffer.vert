#version 330 core
// torchocc G-buffer pass: view-space position and normal (OpenGL camera frame).
layout(location = 0) in vec3 position;
#ifdef NORMAL_LOC
layout(location = NORMAL_LOC) in vec3 normal;
#endif
layout(location = INST_M_LOC) in mat4 inst_m;

uniform mat4 M;
uniform mat4 V;
uniform mat4 P;

out vec3 view_position;
out vec3 view_normal;

void main()
{
    mat4 MV = V * M * inst_m;
    vec4 p = MV * vec4(position, 1.0);
    view_position = p.xyz;
    gl_Position = P * p;
#ifdef NORMAL_LOC
    view_normal = mat3(transpose(inverse(MV))) * normal;
#else
    view_normal = vec3(0.0);
#endif
}

// Vertex stage for all shading modes; SHADING_FLAT / SHADING_GOURAUD / SHADING_PHONG is defined
// by the renderer in front of this file.
in vec3 in_position;
in vec3 in_normal;
in vec4 in_color;            // raw uint8 0..255 (see renderer: moderngl cannot bind it normalized)

uniform mat4 u_modelview;
uniform mat4 u_projection;   // already Y-flipped by the renderer: rows come out top-down
uniform mat3 u_normal_matrix;
uniform bool u_vertex_color;
uniform vec3 u_base_color;

#include "lighting.glsl"

out vec3 v_eye_pos;
out vec3 v_normal;
out vec4 v_color;
#ifdef SHADING_GOURAUD
out vec3 v_back_color;       // two-sided lighting: lit with the flipped normal
#endif

void main() {
    vec4 eye = u_modelview * vec4(in_position, 1.0);
    v_eye_pos = eye.xyz;
    gl_Position = u_projection * eye;
    v_normal = u_normal_matrix * in_normal;
    vec3 base = u_vertex_color ? in_color.rgb * (1.0 / 255.0) : u_base_color;
#ifdef SHADING_GOURAUD
    vec3 v = view_dir(eye.xyz);
    vec3 n = safe_normalize(v_normal, v);
    v_color = vec4(shade(base, n, v), 1.0);
    v_back_color = shade(base, -n, v);
#else
    v_color = vec4(base, 1.0);
#endif
}

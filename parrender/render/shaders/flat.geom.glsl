// Flat shading: the face normal from the triangle's model-space corners, turned into eye space
// by the normal matrix. Unlike screen-space derivatives this is the same for every tile, so tiled
// frames match the full frame exactly; unlike eye-space corners it keeps its precision when the
// view carries a huge translation (a telephoto camera 1e5 units away).
layout(triangles) in;
layout(triangle_strip, max_vertices = 3) out;

in vec3 v_eye_pos[];
in vec3 v_model_pos[];
in vec3 v_normal[];
in vec4 v_color[];

uniform bool u_ortho;
uniform mat3 u_normal_matrix;

out vec3 g_eye_pos;
out vec4 g_color;
flat out vec3 g_face_normal;

void main() {
    vec3 n = u_normal_matrix * cross(v_model_pos[1] - v_model_pos[0], v_model_pos[2] - v_model_pos[0]);
    // two-sided: orient the face towards the viewer, whatever its winding
    vec3 to_eye = u_ortho ? vec3(0.0, 0.0, 1.0) : -v_eye_pos[0];
    if (dot(n, to_eye) < 0.0) n = -n;
    float len = length(n);
    n = len > 1e-30 ? n / len : vec3(0.0, 0.0, 1.0);
    for (int i = 0; i < 3; ++i) {
        gl_Position = gl_in[i].gl_Position;
        g_eye_pos = v_eye_pos[i];
        g_color = v_color[i];
        g_face_normal = n;
        EmitVertex();
    }
    EndPrimitive();
}

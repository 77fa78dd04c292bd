// Flat shading: the face normal from the triangle's eye-space corners. Unlike screen-space
// derivatives this is the same for every tile, so tiled frames match the full frame exactly.
layout(triangles) in;
layout(triangle_strip, max_vertices = 3) out;

in vec3 v_eye_pos[];
in vec3 v_normal[];
in vec4 v_color[];

uniform bool u_ortho;

out vec3 g_eye_pos;
out vec4 g_color;
flat out vec3 g_face_normal;

void main() {
    vec3 n = cross(v_eye_pos[1] - v_eye_pos[0], v_eye_pos[2] - v_eye_pos[0]);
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

// Fragment stage for all shading modes (see mesh.vert.glsl).
#include "lighting.glsl"

#ifdef SHADING_FLAT
in vec3 g_eye_pos;
in vec4 g_color;
flat in vec3 g_face_normal;
#else
in vec3 v_eye_pos;
in vec3 v_normal;
in vec4 v_color;
#endif
#ifdef SHADING_GOURAUD
in vec3 v_back_color;
#endif

out vec4 f_color;

void main() {
#if defined(SHADING_FLAT)
    f_color = vec4(shade(g_color.rgb, g_face_normal, view_dir(g_eye_pos)), 1.0);
#elif defined(SHADING_GOURAUD)
    f_color = gl_FrontFacing ? v_color : vec4(v_back_color, 1.0);
#else
    vec3 v = view_dir(v_eye_pos);
    vec3 n = safe_normalize(v_normal, v);
    if (!gl_FrontFacing) n = -n;   // two-sided lighting for open scans
    f_color = vec4(shade(v_color.rgb, n, v), 1.0);
#endif
}

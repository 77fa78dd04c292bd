// Fragment stage for all shading modes (see mesh.vert.glsl). Two-sided lighting throughout:
// open scans show their inner side, lit with the flipped normal.
#include "lighting.glsl"

#ifdef VERTEX_COLOR
in vec3 v_color;
#define BASE_COLOR v_color
#elif defined(ITEM_COLOR)
flat in vec3 v_item_color;   // one colour per draw item (its tree depth's, color_mode 'levels')
#define BASE_COLOR v_item_color
#else
uniform vec3 u_base_color;   // the material colour (demo colour, white, or a colourless model's)
#define BASE_COLOR u_base_color
#endif

#if defined(SHADING_FLAT)
in vec3 v_model_pos;
uniform mat3 u_normal_matrix;
#elif defined(SHADING_GOURAUD)
in vec4 v_light;
#else
in vec3 v_normal;
#endif

out vec4 f_color;

void main() {
#if defined(SHADING_FLAT)
    // The face's plane from the screen derivatives of the model position: the same for every
    // pixel of the triangle, with no normal attribute and no geometry stage. Tiles are drawn with
    // the full frame's viewport (see the renderer), so their derivatives, and hence their pixels,
    // equal the full frame's. The cross product of screen-space derivatives points at the viewer
    // whichever way the triangle is wound: two-sided by construction (the Y-flipped projection
    // turns the screen's handedness, hence the sign).
    vec3 n = u_normal_matrix * cross(dFdy(v_model_pos), dFdx(v_model_pos));
    float len2 = dot(n, n);
    float z = len2 > 1e-38 ? n.z * inversesqrt(len2) : 1.0;
    f_color = vec4(shade(BASE_COLOR, z), 1.0);
#elif defined(SHADING_GOURAUD)
    vec2 light = gl_FrontFacing ? v_light.xy : v_light.zw;
    f_color = vec4(BASE_COLOR * (AMBIENT + DIFFUSE * light.x) + vec3(SPECULAR * light.y), 1.0);
#else
    float len2 = dot(v_normal, v_normal);
    // a zero normal (isolated degenerate geometry) is lit as facing the viewer on both sides
    float z = len2 > 1e-30 ? (gl_FrontFacing ? v_normal.z : -v_normal.z) * inversesqrt(len2) : 1.0;
    f_color = vec4(shade(BASE_COLOR, z), 1.0);
#endif
}

// Vertex stage for all shading modes. The renderer defines, in front of this file, one of
// SHADING_FLAT / SHADING_GOURAUD / SHADING_PHONG, and only what the model and the settings use:
// POSITION_UNORM16, NORMAL_OCT (with NORMAL_OCT_MAX) for the compact vertex formats (encoders and
// a numpy copy of these decoders: parrender/render/quantize.py), VERTEX_COLOR when per-vertex
// colours are drawn and ITEM_COLOR when each draw item has one colour (color_mode 'levels'). Every stage passes on only the varyings its shading reads: software
// rasterizers pay per vertex and per fragment for each one.
#ifdef POSITION_UNORM16
in vec3 in_position;         // raw uint16 0..65535: the offset in the leaf's box, in steps
in vec3 in_leaf_lo;          // per leaf: instanced attribute, fetched at the command's baseInstance
in vec3 in_leaf_step;        // box extent / 65535 (0 on a flat axis)
#else
in vec3 in_position;
#endif
#ifndef SHADING_FLAT
#ifdef NORMAL_OCT
in vec2 in_normal;           // raw snorm integers of the octahedral encoding
#else
in vec3 in_normal;
#endif
#endif
#ifdef VERTEX_COLOR
in vec4 in_color;            // raw uint8 0..255 (see renderer: moderngl cannot bind it normalized)
out vec3 v_color;
#endif
#ifdef ITEM_COLOR
in vec3 in_item_color;       // per draw item: instanced attribute, fetched at the command's baseInstance
flat out vec3 v_item_color;
#endif

uniform mat4 u_mvp;          // projection x view, multiplied in float64 and Y-flipped by the renderer
#ifndef SHADING_FLAT
uniform mat3 u_normal_matrix;  // view rotation: eye-space normals
#endif

#include "lighting.glsl"

#if defined(SHADING_FLAT)
out vec3 v_model_pos;        // the fragment stage takes the face normal from its screen derivatives
#elif defined(SHADING_GOURAUD)
out vec4 v_light;            // (diffuse, specular) factors lit from the front, then from the back
#else
out vec3 v_normal;           // eye space, interpolated and normalized per fragment
#endif

vec3 model_position() {
#ifdef POSITION_UNORM16
    return in_leaf_lo + in_position * in_leaf_step;
#else
    return in_position;
#endif
}

#ifndef SHADING_FLAT
vec3 model_normal() {
#ifdef NORMAL_OCT
    // the code one below the snorm range marks a zero normal: keep it zero (lit as facing the viewer)
    if (in_normal.x < -NORMAL_OCT_MAX - 0.5) return vec3(0.0);
    vec2 e = clamp(in_normal * (1.0 / NORMAL_OCT_MAX), -1.0, 1.0);
    vec3 n = vec3(e, 1.0 - abs(e.x) - abs(e.y));
    float t = max(-n.z, 0.0);   // lower hemisphere: unfold the square's corners
    n.x += n.x >= 0.0 ? -t : t;
    n.y += n.y >= 0.0 ? -t : t;
    // unit length, like the float32 normals, so that interpolation weighs vertices alike
    return normalize(n);
#else
    return in_normal;
#endif
}
#endif

void main() {
    vec3 model = model_position();
    gl_Position = u_mvp * vec4(model, 1.0);
#ifdef VERTEX_COLOR
    v_color = in_color.rgb * (1.0 / 255.0);
#endif
#ifdef ITEM_COLOR
    v_item_color = in_item_color;
#endif
#if defined(SHADING_FLAT)
    v_model_pos = model;
#elif defined(SHADING_GOURAUD)
    vec3 n = u_normal_matrix * model_normal();
    float len2 = dot(n, n);
    // a zero normal (isolated degenerate geometry) is lit as facing the viewer on both sides
    float z = len2 > 1e-30 ? n.z * inversesqrt(len2) : 1.0;
    float lit = len2 > 1e-30 ? abs(z) : 1.0;
    float s = specular(lit);
    // one side faces the light, the other gets the ambient term only (both, for a zero normal)
    v_light = vec4(z >= 0.0 || len2 <= 1e-30 ? vec2(lit, s) : vec2(0.0), z <= 0.0 ? vec2(lit, s) : vec2(0.0));
#else
    v_normal = u_normal_matrix * model_normal();
#endif
}

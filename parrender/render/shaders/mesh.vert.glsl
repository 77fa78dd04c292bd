// Vertex stage for all shading modes; SHADING_FLAT / SHADING_GOURAUD / SHADING_PHONG is defined
// by the renderer in front of this file, and POSITION_UNORM16 / NORMAL_OCT (with NORMAL_OCT_MAX)
// when the compact vertex formats are chosen (encoders and a numpy copy of these decoders:
// parrender/render/quantize.py).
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
#ifdef SHADING_FLAT
out vec3 v_model_pos;        // the face normal is taken here, before the view's translation
#endif
#ifdef SHADING_GOURAUD
out vec3 v_back_color;       // two-sided lighting: lit with the flipped normal
#endif

vec3 model_position() {
#ifdef POSITION_UNORM16
    return in_leaf_lo + in_position * in_leaf_step;
#else
    return in_position;
#endif
}

vec3 model_normal() {
#if defined(SHADING_FLAT)
    return vec3(0.0);        // the geometry stage computes the face normal
#elif defined(NORMAL_OCT)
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

void main() {
    vec3 model = model_position();
#ifdef SHADING_FLAT
    v_model_pos = model;
#endif
    vec4 eye = u_modelview * vec4(model, 1.0);
    v_eye_pos = eye.xyz;
    gl_Position = u_projection * eye;
    v_normal = u_normal_matrix * model_normal();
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

// Shared lighting: one directional light along eye-space +Z (from the viewer, as in eqPly),
// Blinn-Phong with the halfway vector. The factors are eqPly's light x material products:
// ambient 0.2, diffuse 0.8, specular 0.5 * 0.5, shininess 64.
const vec3 LIGHT_DIR = vec3(0.0, 0.0, 1.0);
const float AMBIENT = 0.2;
const float DIFFUSE = 0.8;
const float SPECULAR = 0.25;
const float SHININESS = 64.0;

uniform bool u_ortho;

vec3 view_dir(vec3 eye_pos) {
    // local viewer for perspective (exact highlights); parallel rays for orthographic
    if (u_ortho) return vec3(0.0, 0.0, 1.0);
    float len = length(eye_pos);
    return len > 0.0 ? -eye_pos / len : vec3(0.0, 0.0, 1.0);
}

vec3 safe_normalize(vec3 n, vec3 fallback) {
    // zero normals (isolated degenerate geometry) would give NaN colors
    float len = length(n);
    return len > 1e-20 ? n / len : fallback;
}

vec3 shade(vec3 base, vec3 n, vec3 v) {
    float ndl = max(dot(n, LIGHT_DIR), 0.0);
    vec3 h = normalize(LIGHT_DIR + v);
    float spec = ndl > 0.0 ? pow(max(dot(n, h), 0.0), SHININESS) : 0.0;
    return min(base * (AMBIENT + DIFFUSE * ndl) + vec3(SPECULAR * spec), vec3(1.0));
}

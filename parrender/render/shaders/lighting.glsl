// Shared lighting: eqPly's head light (a directional light along eye-space +Z) seen by an
// infinitely distant viewer (fixed-function GL's default, LIGHT_MODEL_LOCAL_VIEWER off), so the
// Blinn-Phong halfway vector is +Z too and the whole lighting is a function of the eye-space
// normal's z alone: no view vector, no eye position to carry from vertex to fragment.
// AMBIENT + DIFFUSE + SPECULAR = 1, so a white surface facing the light is exactly white and no
// colour in [0, 1] ever clips.
const float AMBIENT = 0.15;
const float DIFFUSE = 0.7;
const float SPECULAR = 0.15;
// shininess 64 (eqPly's), as six squarings: exact, and cheaper than pow's exp2(log2) in software

float specular(float ndl) {
    float s = ndl * ndl;
    s *= s; s *= s; s *= s; s *= s; s *= s;
    return s;
}

// ``facing_z``: the z of the unit eye-space normal turned towards the viewer's side of the face
vec3 shade(vec3 base, float facing_z) {
    float ndl = max(facing_z, 0.0);
    return base * (AMBIENT + DIFFUSE * ndl) + vec3(SPECULAR * specular(ndl));
}

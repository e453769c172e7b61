#version 330 core
// torchocc G-buffer pass. Written into a float RGBA32F buffer:
//   geometry pass: (normal.xyz in the OpenGL camera frame, positive view-space z)
//   material pass: (albedo.rgb, roughness)
//   back pass: the nearest back-facing surface, (0, 0, 0, positive view-space z);
//   with outward-wound closed meshes that is where the pixel ray leaves the first object it enters
struct Material {
    vec3 emissive_factor;
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
};
uniform Material material;

in vec3 view_position;
in vec3 view_normal;
out vec4 frag_color;

void main()
{
// (pyrender resolves each "#ifdef NAME" itself, so the passes nest instead of using #elif)
#ifdef TORCHOCC_MATERIAL_PASS
    frag_color = vec4(material.base_color_factor.rgb, material.roughness_factor);
#else
#ifdef TORCHOCC_BACK_PASS
    if (gl_FrontFacing) {
        discard;
    }
    frag_color = vec4(0.0, 0.0, 0.0, -view_position.z);
#else
    vec3 n = view_normal;
    if (dot(n, n) < 1e-20) {
        // no vertex normals: the facet's geometric normal
        n = cross(dFdx(view_position), dFdy(view_position));
    }
    frag_color = vec4(normalize(n), -view_position.z);
#endif
#endif
}

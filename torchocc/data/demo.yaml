# The README demo: full-resolution "high" GTAO (the default model, the visibility bitmask, with the
# second depth layer where the G-buffer has one) with bent normals and multi-bounce, and the lit
# frame under a sky with a sun (the SH transfer and the specular occlusion; docs/shading.md).
gtao:
  preset: high
  radius: 1.0
outputs: [visibility, bent_normal, multibounce, specular_occlusion, radiance]
previews: true
shading:
  light: sky_sun

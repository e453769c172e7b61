# The README demo: full-resolution "high" GTAO (the default model, the visibility bitmask, with the
# second depth layer where the G-buffer has one) with bent normals and multi-bounce.
gtao:
  preset: high
  radius: 1.0
outputs: [visibility, bent_normal, multibounce, specular_occlusion]
previews: true

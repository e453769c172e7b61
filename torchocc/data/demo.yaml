# The README demo: full-resolution "high" GTAO with bent normals and multi-bounce.
gtao:
  preset: high
  radius: 1.0
outputs: [visibility, bent_normal, multibounce, specular_occlusion]
previews: true

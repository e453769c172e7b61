# Highest quality (slow): 32 slices x 64 steps per side at full resolution.
gtao:
  preset: reference
  radius: 1.0
outputs: [visibility, bent_normal, multibounce, specular_occlusion]
half_outputs: false

# Full resolution, "ultra" preset, no denoising needed.
gtao:
  preset: ultra
  radius: 1.0
outputs: [visibility, bent_normal, multibounce, specular_occlusion]

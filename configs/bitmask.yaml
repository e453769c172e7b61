# Thin geometry and glossy surfaces: the "high" preset with the visibility bitmask (the default
# model, named here; it reads the G-buffer's second depth layer where the EXR has one) and the
# specular occlusion integrated over its slices: the most accurate specular occlusion of the
# library at roughness <= 0.5, and the slowest (docs/gtso.md, "What the numbers say"; scripts/gtso_report.py times each part).
gtao:
  preset: high
  radius: 1.0
  occlusion: bitmask
gtso_method: bitmask
outputs: [visibility, bent_normal, multibounce, specular_occlusion]

# The lit frame: GTAO "high" (the default model) with the SH transfer, GTSO from the slices, and
# image-based lighting of the G-buffer (docs/shading.md). Writes the linear radiance into the output
# EXR (radiance.R/G/B) and a tone-mapped sRGB <frame>_lit.png. The G-buffer needs albedo and a
# camera pose.
gtao:
  preset: high
  radius: 1.0
gtso_method: bitmask
outputs: [visibility, specular_occlusion, radiance]
shading:
  light: sky_sun        # white, sky, sky_sun, studio, or a lat-long EXR path relative to this file
  diffuse: sh_transfer  # none, ao, multibounce, bent_normal, sh_transfer
  transfer: sh2         # sh3: bands 0..3, closer under a sun or lamps, a larger share of the pass
  specular: gtso        # the pipeline's specular occlusion (gtso_method), or none
  exposure: 0.5

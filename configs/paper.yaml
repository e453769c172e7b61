# The paper's production path (Jimenez et al. 2016, §6): half resolution, one slice of
# 6 steps per side with the spatio-temporal noise, the 4x4 spatial filter and temporal
# reprojection (sequences with poses; others run per frame).
gtao:
  preset: paper
  radius: 1.0
resolution: 2
downsample: nearest
spatial: true
temporal: true
temporal_max_frames: 24
outputs: [visibility, multibounce, specular_occlusion]

# high-tracking-noise: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
tracking:
  marker_noise_mm: 1.0
  occlusion_rate: 0.05

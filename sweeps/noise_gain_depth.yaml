# lpguide sweep: how tracking noise and the console's gain and depth move the accuracy metrics.
# Run: lpguide sweep sweeps/noise_gain_depth.yaml --out out/sweeps/noise_gain_depth [--workers N]
# 3 x 3 x 3 settings x 3 seeds = 81 runs (each ~1-2 min and ~1.8 GiB on the default scenario).
description: >-
  Vicon marker noise (0, 0.5, 1.0 mm per axis) x console gain (30, 60, 90) x depth (4, 5, 6 in)
  on the default scenario (kyoto-lp2a, thesis protocol), three seeds per setting.
base: ../scenarios/default.yaml
mode: grid
axes:
  tracking.marker_noise_mm: [0.0, 0.5, 1.0]
  ultrasound.gain: [30, 60, 90]
  ultrasound.depth_in: [4, 5, 6]
seeds: [0, 1, 2]

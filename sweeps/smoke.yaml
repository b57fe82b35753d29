# lpguide sweep: a tiny sweep (2 runs of ~7 s each) to check the sweep machinery end to end.
# Run: lpguide sweep sweeps/smoke.yaml --out out/sweeps/smoke
description: Smoke test of lpguide sweep, two gains on a tiny ssm-mean scenario.
base:  # inline scenario: ssm-mean, coarse MRI, few lines, 2 dynamic frames
  phantom: {name: ssm-mean}
  mri: {voxel_mm: [1.5, 1.5, 2.0]}
  ultrasound: {lines: 48, samples: 300}
  protocol: {dynamic_frames: 2, frame_rate_hz: 0.15, landmark_captures: [L2, L3, L4]}
mode: grid
axes:
  ultrasound.gain: [40, 80]
seeds: [0]

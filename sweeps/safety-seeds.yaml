# lpguide sweep: more seeds of the safety matrix's cases nearest the margin (issue 11)
# Run: lpguide sweep sweeps/safety-seeds.yaml --out out/sweeps/safety-seeds [--workers N]  (~27 min on 2 cores)
description: >-
  The cases of sweeps/safety.yaml whose shown frames come nearest the 2 mm margin, and the
  shipped obese scenario, on seeds 3-6 (safety.yaml runs 0-2): unsafe_frames_shown must stay 0.
base: ../scenarios/default.yaml
mode: cases
cases:
  default: {}
  obese:  # scenarios/obese.yaml
    phantom.skin_depth_mm: 60.0
    ultrasound.depth_in: 6
  patient-motion-transverse:
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    protocol.dynamic_transverse_every: 3
  patient-motion-reference-transverse:
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    tracking.patient_reference: true
    protocol.dynamic_transverse_every: 3
  high-tracking-noise:
    tracking.marker_noise_mm: 1.0
    tracking.occlusion_rate: 0.05
seeds: [3, 4, 5, 6]

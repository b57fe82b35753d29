# lpguide sweep: the real rig's error budget (issue 12, part 4): each source alone, then all
# together (scenarios/realistic.yaml), five seeds each, against the default twin.
# Run: lpguide sweep sweeps/error_budget.yaml --out out/sweeps/error_budget --workers 2  (45 runs, ~30 min on 2 cores)
description: >-
  What each error source of a real rig adds to the registration's target error, the target's
  error in the image and the frames shown while wrong: the probe calibration (0.5 mm / 0.5 deg
  per axis), the speed of sound (15 mm of fat at 1450 m/s over muscle at 1580 m/s), the planning
  landmarks marked on the MRI with 2 mm error, the landmark captures 4 mm off, a T1-weighted MRI
  (bright marrow in a dark cortical shell) to segment, the probe pressed 3 +- 1 mm into the back
  (the patient pushed by 30 % of it), the B-mode of real tissue, and all of them.
base: ../scenarios/default.yaml
mode: cases
cases:
  none: {}
  calibration:
    tracking.calibration_error_mm: 0.5
    tracking.calibration_error_deg: 0.5
  sound-speed:
    ultrasound.fat_thickness_mm: 15.0
    ultrasound.fat_sound_speed_m_s: 1450.0
    ultrasound.tissue_sound_speed_m_s: 1580.0
  mri-landmarks:
    mri.landmark_error_mm: 2.0
  capture-offset:
    protocol.landmark_capture_offset_mm: 4.0
  mri-appearance:
    mri.appearance: t1
  probe-pressure:
    protocol.probe_press_mm: 3.0
    protocol.probe_press_variation_mm: 1.0
  us-appearance:  # the B-mode of real tissue (sim/ultrasound/appearances/tissue-fit.json)
    ultrasound.appearance: tissue-fit
  all:  # scenarios/realistic.yaml
    tracking.calibration_error_mm: 0.5
    tracking.calibration_error_deg: 0.5
    ultrasound.appearance: tissue-fit
    ultrasound.fat_thickness_mm: 15.0
    ultrasound.fat_sound_speed_m_s: 1450.0
    ultrasound.tissue_sound_speed_m_s: 1580.0
    mri.landmark_error_mm: 2.0
    mri.appearance: t1
    protocol.landmark_capture_offset_mm: 4.0
    protocol.probe_press_mm: 3.0
    protocol.probe_press_variation_mm: 1.0
seeds: [0, 1, 2, 3, 4]

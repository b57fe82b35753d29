# lpguide sweep: the safety matrix of issue 11 -- is guidance ever shown while it is wrong?
# Run: lpguide sweep sweeps/safety.yaml --out out/sweeps/safety [--workers N]
# Every case x 3 seeds; look at unsafe_frames_shown (must be 0 everywhere), guidance_availability,
# shown_target_error_mm_p95, drawn_bone_path_fraction and predicted_error_calibration.
description: >-
  The default scenario and the conditions a real rig meets: the thesis' own pipeline (landmarks +
  point-to-point ICP, in-plane local optimisation) on kyoto-lp2a and visible-human, patient motion (with and without interleaved transverse frames, and with a registration sweep that comes back; on a rig with a patient reference, with its faults),
  high tracking noise, 30 % marker occlusion, a probe calibration off by 0.5 mm / 0.5 deg, tissue not at the scanner's 1540 m/s, the spine flexed by 8 deg per level against the MRI, all of a real rig's modelled error sources together (scenarios/realistic.yaml), a T1 MRI segmented as if its bone were bright (the marrow: every surface a cortex inside), a capture card that scales and compresses the screen or reads its levels as TV range, and each tracking fault of poses.csv; three seeds each.
base: ../scenarios/default.yaml
mode: cases
cases:
  default: {}
  thesis-pipeline:
    pipeline.edge_method: thesis
    pipeline.registration: thesis
    pipeline.local_optimisation: in-plane
  thesis-pipeline-vh:
    phantom.name: visible-human
    pipeline.edge_method: thesis
    pipeline.registration: thesis
    pipeline.local_optimisation: in-plane
  patient-motion:  # scenarios/patient-motion.yaml
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
  patient-motion-transverse:  # the same, every 3rd dynamic frame transverse (re-observes lateral motion)
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    protocol.dynamic_transverse_every: 3
  patient-motion-return-transverse:  # the same, and the registration sweep comes back up to L1 (a longer session)
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    protocol.dynamic_transverse_every: 3
    protocol.registration_return: true
  patient-motion-reference:  # the same on a rig that tracks a reference on the patient's skin
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    tracking.patient_reference: true
  patient-motion-reference-transverse:  # scenarios/patient-motion-reference.yaml: and every 3rd frame transverse
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    tracking.patient_reference: true
    protocol.dynamic_transverse_every: 3
  fault-reference-jump:  # a reference marker jumps 15 mm in 2 frames (its geometry shows it)
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    tracking.patient_reference: true
    protocol.dynamic_transverse_every: 3
    faults.tracking: [reference-jump]
  fault-reference-bump:  # the whole reference knocked 6 mm mid-phase, the patient still (only its move shows it)
    motion.drift_mm_per_min: 3.0
    motion.drift_deg_per_min: 0.5
    motion.breathing_amplitude_mm: 2.0
    tracking.patient_reference: true
    protocol.dynamic_transverse_every: 3
    faults.tracking: [reference-bump]
  high-tracking-noise:  # scenarios/high-tracking-noise.yaml
    tracking.marker_noise_mm: 1.0
    tracking.occlusion_rate: 0.05
  occlusion-0.3: {tracking.occlusion_rate: 0.3}
  flexion-8:  # scenarios/posture-flexion.yaml: the MRI neutral, the puncture flexed 8 deg per level
    posture.flexion_deg_per_level: 8.0
  sound-speed:  # scenarios/sound-speed.yaml: 15 mm of fat at 1450 m/s over muscle at 1580 m/s
    ultrasound.fat_thickness_mm: 15.0
    ultrasound.fat_sound_speed_m_s: 1450.0
    ultrasound.tissue_sound_speed_m_s: 1580.0
  calibration-error:  # scenarios/calibration-error.yaml
    tracking.calibration_error_mm: 0.5
    tracking.calibration_error_deg: 0.5
  realistic:  # scenarios/realistic.yaml: every error source of a real rig that the twin models, stacked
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
  capture-mjpeg-720p:  # sim/capture.py: a 720-line video output scaled to 1080 by a USB card in MJPEG mode
    capture.source_lines: 720
    capture.jpeg_quality: 75
  capture-limited-range:  # the card's TV-range levels (16-235) read as full range
    capture.limited_range: true
  fault-mri-marrow-segmented:  # a T1 MRI segmented as if its bone were bright: the marrow, a cortex inside the bone
    mri.appearance: t1
    pipeline.mri_contrast: bright
  fault-swap-m1-m2: {faults.tracking: [swap-m1-m2]}
  fault-metres: {faults.tracking: [metres]}
  fault-stale-pose: {faults.tracking: [stale-pose]}
  fault-marker-jump: {faults.tracking: [marker-jump]}
  fault-marker-jump-normal: {faults.tracking: [marker-jump-normal]}
  fault-pose-time-old: {faults.tracking: [pose-time-old]}
  fault-pose-time-new: {faults.tracking: [pose-time-new]}
  fault-occlusion-0.5: {faults.tracking: [occlusion-0.5]}
  fault-nan-cell: {faults.tracking: [nan-cell]}
  fault-truncated-last-row: {faults.tracking: [truncated-last-row]}
seeds: [0, 1, 2]

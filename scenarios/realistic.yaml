# realistic: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
# The error sources of a real rig that the default twin leaves out (issue 12, part 4), stacked:
# - the probe calibration (probetip_T_image) off by a seeded error of what a PLUS/fCal
#   calibration achieves: 0.5 mm and 0.5 deg per axis, 1 sigma (about 1 mm / 1 deg overall);
# - the tissue not at the scanner's 1540 m/s: 15 mm of subcutaneous fat at 1450 m/s over muscle
#   at 1580 m/s (Duck 1990), every echo shown at the depth its travel time gives;
# - the planning landmarks (spinous tips, alignment centres, interspinous targets) marked on the
#   MRI with 2 mm RMS error; the truth keeps the true ones;
# - each landmark capture taken with the probe 4 mm off its landmark, in its own direction;
# - a T1-weighted MRI (mri.appearance t1): bright fatty marrow in a dark 1 mm cortical shell, each
#   voxel's own partial volume, so that the segmentation must find the cortex's outer boundary;
# - the probe pressed 3 mm (+- 1 mm, slowly, with the operator's force) into the back: the patient
#   pushed along the beam by 30 % of it (motion.probe_push_share), the tissue under it compressed.
# - the B-mode of real tissue (ultrasound.appearance tissue-fit: fitted to BoneUltrasound_L14, real
#   fascia and muscle over bone; its gray levels, speckle, texture, fall-off with depth and bone echo;
#   README, "How real the twin's B-mode looks").
# The posture change between the MRI and the puncture is scenarios/posture-flexion.yaml.
tracking:
  calibration_error_mm: 0.5
  calibration_error_deg: 0.5
ultrasound:
  appearance: tissue-fit
  fat_thickness_mm: 15.0
  fat_sound_speed_m_s: 1450.0
  tissue_sound_speed_m_s: 1580.0
mri:
  landmark_error_mm: 2.0
  appearance: t1
protocol:
  landmark_capture_offset_mm: 4.0
  probe_press_mm: 3.0
  probe_press_variation_mm: 1.0

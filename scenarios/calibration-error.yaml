# calibration-error: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
# The rig's probe calibration (probetip_T_image) is off by a seeded error of about what a PLUS
# calibration achieves (0.5 mm and 0.5 deg per axis, 1 sigma); the recorded session.json states
# that accuracy, and the pipeline's predicted error bound takes it from there.
tracking:
  calibration_error_mm: 0.5
  calibration_error_deg: 0.5

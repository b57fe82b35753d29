# obese: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
phantom:
  skin_depth_mm: 60.0
ultrasound:
  depth_in: 6

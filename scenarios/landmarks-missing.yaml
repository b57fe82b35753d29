# landmarks-missing: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
protocol:
  landmark_captures: []
pipeline:
  registration: landmark-free

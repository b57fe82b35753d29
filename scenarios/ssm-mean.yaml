# ssm-mean: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
phantom:
  name: ssm-mean
protocol:
  landmark_captures:
  - L2
  - L3
  - L4
  - L5

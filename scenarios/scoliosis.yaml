# scoliosis: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
phantom:
  scoliosis_cobb_deg: 15.0

# visible-human: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
phantom:
  name: visible-human

# patient-motion: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
motion:
  drift_mm_per_min: 3.0
  drift_deg_per_min: 0.5
  breathing_amplitude_mm: 2.0

# patient-motion-reference: scenarios/patient-motion.yaml on a rig that tracks the patient too (a
# three-marker reference on the skin of the left flank, tracked with the probe; the pipeline then
# tracks the probe relative to it), and every 3rd dynamic frame transverse, which re-observes the
# lateral motion the reference does not share with the spine (breathing, skin slip). Differs from
# scenarios/default.yaml only in these keys; the rest take their defaults.
motion:
  drift_mm_per_min: 3.0
  drift_deg_per_min: 0.5
  breathing_amplitude_mm: 2.0
tracking:
  patient_reference: true
protocol:
  dynamic_transverse_every: 3

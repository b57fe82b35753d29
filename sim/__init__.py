"""sim: the digital twin (phantoms, synthetic MRI, and later the ultrasound and tracking simulators).

The twin knows the ground truth; the pipeline (:mod:`lpguide`) must never import this package.
"""

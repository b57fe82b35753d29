# posture-flexion: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
# The MRI shows the neutral spine; at the puncture every intervertebral joint is flexed by 8 deg
# (sim/posture.py: about each joint's centre, L3 fixed), so the interspinous gaps open and the
# vertebrae move against each other: a single rigid world_T_mri cannot fit them all.
posture:
  flexion_deg_per_level: 8.0

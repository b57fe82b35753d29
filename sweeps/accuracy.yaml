# lpguide sweep: the pipeline's accuracy on the default scenario and on the visible-human
# anatomy, five seeds each (the numbers quoted for the pipeline issue).
# Run: lpguide sweep sweeps/accuracy.yaml --out out/sweeps/accuracy
description: >-
  Default scenario (thesis protocol: registration sweep with landmark captures L1-L4, 44 dynamic
  frames, Vicon noise 0.15 mm) on the kyoto-lp2a and visible-human phantoms, seeds 0-4.
base: ../scenarios/default.yaml
mode: grid
axes:
  phantom.name: [kyoto-lp2a, visible-human]
seeds: [0, 1, 2, 3, 4]

# lpguide sweep: the sim-to-real check of issue 12 -- the thesis' own pipeline on the realistic twin
# Run: lpguide sweep sweeps/thesis-realistic.yaml --out out/sweeps/thesis-realistic [--workers N]
description: >-
  The thesis' pipeline configuration (its edge method, its landmarks + point-to-point ICP
  registration, in-plane local optimisation) on scenarios/realistic.yaml, whose IoU of bone masks
  before and after the local step is to be set beside the thesis' 72.15 % and 85.35 % on its real
  phantom; and the thesis' edges and in-plane step after the project's registration, to separate
  what the registration loses from what the edges and the local step do (the default pipeline on
  the same scenario is the safety matrix's realistic case).
base: ../scenarios/realistic.yaml
mode: cases
cases:
  thesis-pipeline:
    pipeline.edge_method: thesis
    pipeline.registration: thesis
    pipeline.local_optimisation: in-plane
  thesis-edges-local:  # the thesis' edge method and in-plane step, the default registration
    pipeline.edge_method: thesis
    pipeline.local_optimisation: in-plane
seeds: [0, 1, 2, 3, 4]

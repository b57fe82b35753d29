# Real L1-L5 and sacrum of the Visible Human male (symmetrized, smoothed), from
# ../shared/data/lumbar-visible-human (BSD-3-Clause, Robin Remus, artisynth_lumbosacralSpineModel).
# Stored in metres with superior +z and posterior -x; rotated into the mri frame (LPS, mm).
description: "Real L1-L5 + sacrum of the Visible Human male (BSD-3-Clause)."
source: lumbar-visible-human     # folder under ../shared/data
scale_to_mm: 1000.0
levels: [L1, L2, L3, L4, L5, S1]
tissue:                          # soft-tissue block and skin (sim/phantom/tissue.py, TissueParams)
  skin_depth_mm: 20.0            # skin to spinous tips; 15-30 normal habitus, 50-80 obese

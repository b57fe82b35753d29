# Real mean L2-L5 shape of a statistical shape model built from 87 patients' CT, from
# ../shared/data/lumbar-ssm-mean (MIT, Allison Clouthier, morphable-lumbar-model). mm.
# Stored with superior +z and posterior -x; rotated into the mri frame (LPS, mm).
description: "Real mean L2-L5 of a statistical shape model from 87 patients (MIT)."
source: lumbar-ssm-mean
levels: [L2, L3, L4, L5]         # the four connected components, cranial to caudal
tissue:
  skin_depth_mm: 20.0

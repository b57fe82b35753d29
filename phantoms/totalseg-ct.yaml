# A real patient's L1-L5 and S1 from the TotalSegmentator example CT (3 mm isotropic) and its
# automatic vertebra label map, ../shared/data/totalsegmentator-ct (Apache-2.0). The labels are a
# segmentation tool's output, not manual truth; meshes are smoothed before marching cubes.
description: "A real patient CT's L1-L5 + S1 from its TotalSegmentator label map (Apache-2.0)."
source: totalsegmentator-ct/example_ct_totalseg_labels.nii.gz
levels: [L1, L2, L3, L4, L5, S1]
tissue:
  skin_depth_mm: 20.0

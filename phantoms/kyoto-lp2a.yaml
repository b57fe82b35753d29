# Procedural bones of a lumbar puncture training phantom like the Kyoto Kagaku Lumbar Puncture
# Simulator IIA: L1-L5 and the top of the sacrum (S1). Built by sim/phantom/kyoto.py.
#
# Frame: mri = DICOM patient LPS, millimetres: +x patient's left, +y posterior (spinous processes
# point to +y), +z superior. Midline x = 0 (before scoliosis); L3 body centre at the origin.
# Units: lengths in mm, angles in degrees. Per-level lists are ordered L1, L2, L3, L4, L5; per-gap
# lists (discs, interspinous gaps) are ordered L1/L2, L2/L3, L3/L4, L4/L5, L5/S1.
# Each vertebra is modelled in its own local frame (same axes as mri when upright: x left,
# y posterior, z along the vertebra's cranial axis; origin at the body centre) and then placed on
# the lordotic curve, rotated to follow its tangent.
description: "Procedural L1-L5 + S1 of a Kyoto Kagaku Lumbar Puncture Simulator IIA-like phantom."
seed: null                       # null = the nominal model exactly; an integer draws `variation`
vertebrae: auto                  # the vertebra shapes: auto = visible-human when ../shared/data has them,
                                 # else procedural (said on stderr); visible-human = the real Visible Human L1-L5 and
                                 # sacrum (../shared/data/lumbar-visible-human), scaled to the body and
                                 # spinous dimensions below (one scale per axis), bent to the lordosis,
                                 # scoliosis and discs below, joints carved 1.5 mm apart
                                 # (sim/phantom/kyoto_real.py); procedural = built from the primitives
                                 # below (sim/phantom/kyoto.py: boxy processes, flat-topped tips)
levels: [L1, L2, L3, L4, L5, S1]

body:                            # vertebral body: kidney-shaped elliptic cylinder, rounded edges
  width_mm:  [42.0, 44.0, 46.0, 48.0, 50.0]   # left-right (target 40-50)
  depth_mm:  [30.0, 31.0, 32.5, 33.5, 34.0]   # antero-posterior (target 30-35)
  height_mm: [26.0, 26.5, 27.0, 27.5, 27.5]   # cranio-caudal at the body centre (target 24-28)
  wedge_deg: [-1.0, 0.0, 0.5, 1.5, 4.0]       # endplate angle, + = anterior taller (lordotic)
  posterior_concavity_mm: 1.5    # kidney shape: depth of the notch in the posterior wall
  waist_mm: 1.2                  # concave sides: inset of the wall at mid-height
  edge_radius_mm: 2.5            # rounding of the endplate rims

disc_height_mm: [10.5, 11.0, 11.0, 11.0, 11.0]   # at the disc centre (target 9-11); wedged by lordosis

lordosis:                        # sagittal curve, concave toward posterior (+y)
  total_deg: 40.0                # L1 upper endplate to S1 upper endplate (Cobb-like, target 40-50)
  # share of the total taken by each segment L1/L2..L5/S1 (normalised); the lumbosacral
  # junction takes the most (~18 deg; ~5.7 deg per lumbar segment). Lordosis closes the gaps
  # between the spinous tips (they converge posteriorly), so more lumbar lordosis or wider
  # interspinous gaps make the derived spinous tip heights smaller (see spinous.min_height_mm)
  segment_weights: [0.14, 0.14, 0.14, 0.14, 0.44]
  tilt_deg: 0.0                  # extra rotation of the whole spine about x after the L1-L5
                                 # chord is made vertical (+ = caudal end moves posterior)

scoliosis:                       # lateral (coronal) curve; rotation of each segment about local y
  cobb_deg: 0.0                  # L1 to L5, + = convex toward +x (patient left)
  segment_weights: [0.25, 0.25, 0.25, 0.25, 0.0]

canal:                           # vertebral foramen (through hole), at the narrowest level
  ap_mm:    [16.5, 16.0, 15.5, 15.0, 15.0]    # antero-posterior (target 15-18)
  width_mm: [21.0, 21.5, 22.0, 23.0, 24.0]    # left-right (target 20-24)
  triangularity: [0.15, 0.25, 0.40, 0.55, 0.65]  # 0 = oval, 1 = triangle with posterior apex
  edge_blend_mm: 1.0             # rounding where the canal is cut out

pedicle:
  length_mm: [9.0, 9.0, 9.0, 9.0, 9.0]        # behind the body's posterior wall (target 8-10)
  width_mm:  [7.5, 8.0, 9.0, 10.5, 13.0]      # transverse
  height_mm: [15.0, 15.0, 14.5, 14.0, 13.0]   # cranio-caudal

lamina:
  thickness_mm: 5.5
  slope_deg: 15.0                # lower edge lies posterior of the upper edge ("down and back")
  top_below_pedicle_mm: 3.0      # upper edge this far below the pedicle's upper edge
  drop_mm: 0.0                   # lower edge this far below the lower endplate (at the centre)

spinous:                         # lateral profile: quadrilateral from the laminae to a blunt tip
  body_to_tip_mm: [60.0, 61.0, 61.0, 59.0, 55.0]  # body posterior wall to tip (target 55-65)
  top_base_z_mm: [5.0, 4.0, 2.5, 0.5, -2.5]       # upper edge at the lamina, local z
  top_angle_deg: [5.0, 4.0, 3.0, 2.0, 0.0]        # upper edge slopes caudally by this angle
  bottom_angle_deg: [14.0, 13.0, 12.0, 11.0, 10.0]  # lower edge slope: steeper, so the tip
                                                  # flares caudally (hatchet-shaped, blunt)
  thickness_base_mm: 5.0         # left-right at the lamina
  thickness_tip_mm: 7.0          # at the tip (blunt; target 5-8)
  edge_radius_mm: 2.5            # rounding of the profile corners (blunt tip)
  min_height_mm: 8.0             # lower bound of the derived tip height (a warning if reached)
  gap_beyond_lamina_mm: 2.0      # gaps are measured on the processes this far behind the laminae
  # the lower edge of each spinous process is placed so that the gap to the next one (least
  # distance between the adjacent spinous processes posterior of their laminae, in the
  # mid-sagittal plane, mm) is exactly this; L5/S1 is to the S1 median crest
interspinous_gap_mm: [12.0, 14.0, 16.0, 18.0, 21.0]   # widens caudally, 10-30 mm
  # with these the derived tip heights are ~17.8, 17.1, 16.1, 15.2, 15.3 mm (L1..L5); e.g.
  # [12, 15, 18, 21, 24] gives ~17.8, 16.1, 14.1, 12.1, 11.0 mm

facet:                           # articular processes and the facet (zygapophyseal) joints
  # per joint T12/L1 (superior processes of L1 only), L1/L2, L2/L3, L3/L4, L4/L5, L5/S1
  x_mm: [13.0, 14.0, 15.0, 16.0, 18.0, 20.0]       # joint centre from the midline
  angle_deg: [20.0, 25.0, 30.0, 38.0, 45.0, 50.0]  # joint plane from the sagittal plane
  y_from_canal_back_mm: -4.0     # joint centre y relative to the canal's posterior wall (lower)
  z_above_endplate_mm: 2.0       # joint centre above the lower vertebra's upper endplate
  half_height_mm: 8.0            # half the cranio-caudal joint extent
  length_mm: 14.0                # joint extent in its plane, horizontally
  superior_thickness_mm: 8.0     # superior articular process, normal to the joint plane
  inferior_thickness_mm: 6.0     # inferior articular process
  overlap_mm: 1.0                # processes are drawn overlapping, then carved apart
  gap_mm: 1.5                    # joint gap left between the articular surfaces (1-3 mm);
                                 # also the least clearance between any two adjacent parts

transverse:                      # transverse processes: flattened round cones
  half_span_mm: [32.0, 36.0, 40.0, 38.0, 40.0]   # midline to tip (tip-to-tip target 60-90)
  base_radius_mm: [5.0, 5.0, 5.5, 5.5, 7.5]
  tip_radius_mm: [3.0, 3.5, 3.5, 3.5, 4.0]
  posterior_offset_mm: [1.0, 2.0, 2.0, 1.0, -1.0]   # tip y minus base y
  rise_mm: [0.0, 0.0, 0.0, 1.0, 3.0]                # tip z minus base z
  flatten: 1.6                   # antero-posterior thickness = height / flatten

sacrum:                          # S1: top of the sacrum, local frame at its body centre
  width_mm: 50.0                 # S1 body
  depth_mm: 35.0
  height_mm: 28.0                # nominal; upper endplate at +height/2
  cut_z_mm: -28.0                # the part ends at this flat cut (local z; S1 and the top of S2)
  canal_ap_mm: 14.0              # sacral canal at S1 (a through hole)
  canal_width_mm: 28.0
  canal_triangularity: 0.8
  pedicle_width_mm: 12.0
  pedicle_height_mm: 16.0
  pedicle_length_mm: 8.0
  ala_span_mm: 52.0              # midline to the lateral edge of each ala
  ala_top_z_mm: 9.0              # upper surface of the alae (local z)
  ala_depth_mm: [-10.0, 22.0]    # y range of the alae
  lamina_top_z_mm: 5.0           # upper edge of the fused laminae (lower border of L5/S1 window)
  crest_tip_y_mm: 52.0           # median crest (S1 spinous tubercle) tip, local y
  crest_top_z_mm: [-6.0, -16.0]  # crest upper edge at the lamina and at the tip, local z
  crest_thickness_mm: 7.0

mesh:
  voxel_mm: 0.4                  # marching-cubes grid (0.35-0.4)
  blend_mm: 3.0                  # smooth-union radius between primitives
  simplify_tolerance_mm: 0.03    # largest surface deviation allowed by the simplification
  threads: 1                     # parts meshed in parallel threads (same result for any number)

variation:                       # used only when a seed is given (numpy default_rng(seed))
  scale_pct: 8.0                 # global size scale, uniform in [1 - 8 %, 1 + 8 %] (all lengths,
                                 # gaps and joint gaps included; about the L3 body centre)
  lordosis_pct: 25.0             # total lordosis times uniform [1 - 25 %, 1 + 25 %]
  scoliosis_cobb_deg: 10.0       # added Cobb angle, uniform in [-10, 10] deg
  disc_height_jitter_mm: 1.0     # each disc height + uniform [-1, 1] mm
  gap_jitter_mm: 2.0             # each interspinous gap + uniform [-2, 2] mm (kept in 10-30)

tissue:                          # soft-tissue block and skin (sim/phantom/tissue.py, TissueParams)
  skin_depth_mm: 20.0            # skin to spinous tips; 15-30 normal habitus, 50-80 obese

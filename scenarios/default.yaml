# lpguide scenario: every key with its default; see sim/scenario.py (SPEC).

seed: 0  # master seed; every random draw of the run is derived from it
phantom:
  name: kyoto-lp2a  # kyoto-lp2a | visible-human | ssm-mean | totalseg-ct | a mesh file path
  seed: null  # anatomical variation seed (kyoto-lp2a); null = nominal
  skin_depth_mm: 20.0  # skin to spinous tips (15-30 normal habitus, 50-80 obese)
  scoliosis_cobb_deg: 0.0  # lateral curve of the kyoto-lp2a spine, deg
  vertebrae: auto  # kyoto-lp2a's vertebra shapes: procedural (boxes, cones and extruded outlines), visible-human (the real Visible Human L1-L5 and sacrum of ../shared/data, scaled to its dimensions and bent to its lordosis, scoliosis and discs; sim/phantom/kyoto_real.py) or auto (visible-human when the shared data folder has them, else procedural, said on stderr; the dataset's phantom/phantom.json records which)
  levels: null  # level names of a mesh file's parts, cranial first
placement:
  translation_mm: [0.0, 0.0, 900.0]  # world position of the mri origin, mm
  rotation_deg: [90.0, 0.0, 0.0]  # world_R_mri as extrinsic xyz Euler angles, deg
  random_translation_mm: 0.0  # extra seeded random translation up to this, mm
  random_rotation_deg: 0.0  # extra seeded random rotation up to this, deg
mri:
  voxel_mm: [0.293, 0.293, 1.0]  # MRI voxel size i, j, k in mm (thesis: 0.293 x 0.293 x 1.0)
  noise_sigma: 20.0  # Rician noise sigma (soft tissue reads 600; bone 1200, or marrow 1250 with appearance t1)
  bias_field: 0.1  # bias field amplitude (fraction, +-)
  appearance: ideal  # ideal (bone bright up to its surface) or t1 (as a patient's T1-weighted spin echo: bright fatty marrow in a dark cortical shell, CSF below muscle, each voxel's own partial volume; sim/mri.py)
  cortex_mm: 1.0  # thickness of the dark cortical shell with appearance t1, mm (lumbar laminae and spinous processes about 1, the vertebral body's shell 0.2-0.5)
  landmark_error_mm: 0.0  # error of each planning landmark the clinician marks on the MRI (spinous tips, alignment centres, interspinous targets): RMS over the three axes of a seeded Gaussian draw, mm; the truth keeps the true ones (manual landmarks on MR: about 2 mm)
ultrasound:
  depth_in: 5  # console depth setting, inches (thesis: 5)
  gain: 60.0  # console gain 0-100 (thesis: 60)
  frequency_mhz: 6.0  # centre frequency, MHz (9L: 3-8)
  lines: 256  # scan lines across the 53 mm field
  samples: 1000  # axial samples per line
  dynamic_range_db: 60.0  # log-compression dynamic range, dB
  tgc_db: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # time-gain compensation sliders, dB, shallow to deep
  speckle: 1.0  # scatterer strength (tissue echogenicity) relative to the default
  noise_floor: 1.0  # electronic noise relative to the default (-24 dB re speckle)
  reverberation: 0.0  # reverberation strength (0 = off)
  tissue_sound_speed_m_s: 1540.0  # speed of sound in the tissue under the fat, m/s; the scanner assumes 1540 (muscle about 1580, Duck 1990)
  fat_sound_speed_m_s: 1540.0  # speed of sound in the subcutaneous fat, m/s (about 1450, Duck 1990)
  fat_thickness_mm: 0.0  # subcutaneous fat under the skin along each scan line at fat_sound_speed_m_s, mm (0: none)
  appearance: ideal  # display, attenuation, aperture and bone-echo settings: ideal (the twin as built) or one fitted to real ultrasound (sim/ultrasound/appearances/: plus-fit, to the two PLUS recordings; spine-phantom-fit, to the spine phantom's alone, on tips 10 mm deep: set phantom.skin_depth_mm 10 with it; tissue-fit, to real tissue (fascia, muscle) over bone, BoneUltrasound_L14, the realistic scenario's; python -m experiments.fit_appearance)
tracking:
  marker_noise_mm: 0.15  # Gaussian noise per marker per axis, mm (Vicon static accuracy)
  rate_hz: 100.0  # tracker rate, Hz
  latency_ms: 0.0  # tracker clock offset against the video, ms
  occlusion_rate: 0.0  # fraction of marker samples occluded
  calibration_error_mm: 0.0  # error of the rig's probe calibration (probetip_T_image), translation per axis (seeded draw), mm
  calibration_error_deg: 0.0  # error of the rig's probe calibration, rotation per axis about the probe face (seeded draw), deg
  patient_reference: false  # a three-marker reference on the patient's skin (left flank, over the pelvis), tracked with the probe: the pipeline then tracks the probe relative to the patient (PLUS's ProbeToReference)
  reference_breathing_fraction: 0.5  # how much of the spine's breathing motion the reference shares (the skin over the pelvis moves less than the lumbar spine)
  reference_slip_mm_per_min: 0.5  # the skin under the reference sliding over the bone, mm/min (seeded direction along the skin)
protocol:
  frame_rate_hz: 0.5  # screen capture rate, frames/s (thesis: 0.5)
  registration_sweep: true  # run the horizontal registration sweep L1 -> L5
  sweep_speed_mm_s: 2.0  # how fast the probe moves along the spine in the registration sweep, mm/s (with frame_rate_hz: how many sweep frames; a rig streaming at 30 frames/s sweeps faster to keep the sweep short)
  registration_return: false  # the registration sweep goes back up to L1 after L5 (each level seen twice: patient drift during it moves the registration instead of turning it, and shows as the passes' difference)
  landmark_captures: [L1, L2, L3, L4]  # levels with a landmark capture (thesis: L1-L4); [] = none
  landmark_capture_offset_mm: 0.0  # how far from each landmark the operator holds the probe for its capture, mm, in a seeded direction along the skin (placed by eye over a spinous process: 3-5 mm)
  dynamic_frames: 44  # frames of the vertical dynamic sweep (thesis: 44)
  dynamic_transverse_every: 0  # every N-th dynamic frame transverse (probe across the spine, re-observing lateral motion; experimental, see the README's safety matrix); 0 = all sagittal
  probe_press_mm: 0.0  # how far the operator presses the probe face into the skin, mm (sim/pressure.py: the tissue under it compressed, the patient pushed by motion.probe_push_share of it; a few mm in practice: the ultrasound depth of the epidural space reads a few mm shorter than the needle's)
  probe_press_variation_mm: 0.0  # RMS of the press's slow variation with the operator's force (periods 4-15 s), mm
  pairing: latest  # pose for each frame: the thesis' latest sample, or interpolated
capture:
  source_lines: 0  # lines of the console's video output that the capture card scales to the 1080-line screen (e.g. 720 for a 720p output); 0 = 1080, no scaling
  jpeg_quality: 0  # MJPEG quality of the capture card's compression, 1-100 (IJG scale; 0 = lossless, an uncompressed YUY2/RGB capture; the real PLUS recordings show no block artefacts, so there is no measured default)
  limited_range: false  # the card delivers TV-range levels (16-235) that are read as full range: every gray level compressed into 16-235
motion:
  drift_mm_per_min: 0.0  # slow patient drift, mm/min
  drift_deg_per_min: 0.0  # slow patient rotation, deg/min
  breathing_amplitude_mm: 0.0  # breathing motion amplitude, mm
  probe_push_share: 0.3  # share of the probe's press that moves the whole patient along the beam (a prone patient on a soft support); the rest compresses the tissue under the probe. Only with protocol.probe_press_mm or _variation_mm
  breathing_period_s: 4.0  # breathing period, s
posture:
  flexion_deg_per_level: 0.0  # flexion added at each intervertebral joint between the MRI (neutral) and the procedure, deg; 0 = rigid
faults:
  tracking: []  # tracking faults injected into the recorded poses.csv, in order (sim/faults.py TRACKING_FAULTS: swap-m1-m2, metres, stale-pose, marker-jump, marker-jump-normal, pose-time-old, pose-time-new, occlusion-0.5, nan-cell, truncated-last-row, reference-jump, reference-bump); [] = none
pipeline:
  edge_method: auto  # bone edge method (auto = dp)
  registration: robust  # registration variant (thesis: landmarks + point-to-point ICP; robust: + roll search, point-to-plane Tukey ICP on the visible surface)
  landmark_capture: skin-contact  # what a landmark capture measures (skin-contact: the centre of the probe's face, matched to the MRI's skin straight posterior of the alignment centre; bone-centroid: the centroid of the capture frames' bone edges, matched to the alignment centre: the thesis' way, off by the bone the detector misses)
  local_optimisation: 6dof  # per-frame refinement (in-plane: the thesis' Algorithm 1, carried; 6dof: a filter over a window of frames in 6 DoF, plus each frame's in-plane view)
  mri_contrast: auto  # where the MRI's bone surface is: auto (measured: lpguide.mri.segment.bone_contrast), bright (the iso-surface at the threshold: bone bright to its surface) or cortex (the outer boundary of the dark shell around bright marrow, a T1-weighted MRI)
  icp:
    max_corr_mm: 3.0  # final ICP correspondence distance, mm
    min_fitness: 0.75  # robust variant: below this fitness the landmark-free initialisation is tried too
    surface_spacing_mm: 1.0  # spacing of the MRI surface points matched, mm
    per_vertebra: true  # after the rigid registration, refine each vertebra on its own (lpguide.registration.per_vertebra; in registration.json)
    per_vertebra_apply_mm: 1.0  # when the per-vertebra registration moves a target farther than this from the rigid one, the guidance draws with the MRI deformed into the per-vertebra shape, mm
    per_vertebra_min_points: 150  # a vertebra with fewer sweep points takes its neighbours' motion
  sweep:
    min_usable_frames: 3  # fewest registration frames with a usable pose
    min_usable_fraction: 0.1  # smallest fraction of the sweep's frames with a usable pose
    min_points: 50  # fewest bone points in the ultrasound cloud
  tracking:
    marker_tolerance_mm: null  # fixed tolerance on each cuff marker distance, mm (null: 5x the measured distance noise, within the min and max)
    min_marker_tolerance_mm: 1.0  # lower bound of the derived tolerance, mm
    max_marker_tolerance_mm: 5.0  # upper bound of the derived tolerance, mm
    noise_factor: 5.0  # derived tolerance / distance noise
    max_pose_offset_ms: null  # largest image time minus pose time, ms (null: one tracker period + the stated latency + the slack)
    clock_slack_ms: 2.0  # clock jitter allowed on both sides, ms
    max_scale_error: 0.2  # a cuff this fraction larger or smaller than the calibration's is a units error
    max_reference_step_mm: 3.0  # the patient reference moving farther between two frames (at the targets) withholds and counts the move as error: it was bumped, or the patient moved, mm
    max_reference_step_deg: 2.0  # the same for its rotation between two frames, deg
  tracker:
    window_frames: 4  # frames whose edge points are fitted together
    sigma_point_mm: 1.0  # error of one edge point along the surface normal, mm
    pose_sigma_mm: 0.5  # tracking error a frame's points share, mm
    pose_sigma_deg: 0.3  # tracking rotation error a frame's points share, deg
    prior_sigma_mm: 0.5  # trust in the registration, mm (without the sweep's frame count)
    prior_sigma_deg: 0.5  # trust in the registration, deg
    process_mm_per_sqrt_s: 0.1  # random-walk patient motion, mm per sqrt(s)
    process_deg_per_sqrt_s: 0.02  # random-walk patient rotation, deg per sqrt(s)
    max_corr_mm: 5.0  # largest point-to-surface match, mm
    huber_mm: 1.0  # Huber weight threshold of the residuals, mm
    iterations: 8  # Gauss-Newton iterations per frame
    column_step: 4  # use every k-th edge column
    gate_chi2: 22.46  # reject an update whose Mahalanobis norm is above this (chi-square, 6 dof; 22.46 = p 0.999)
    lost_after_rejections: 3  # rejected updates in a row that withhold guidance
    surface_spacing_mm: 0.5  # spacing of the posterior-visible MRI surface points, mm
    surface_tilt_deg: 25.0  # probe rocking (each way) the visible surface allows for, deg
  integrity:
    max_probe_tilt_deg: 60.0  # largest angle between the probe's beam (reversed) and the registered spine's posterior, deg
    max_skin_gap_mm: 10.0  # largest distance from the probe face to the registered MRI skin, mm
    max_cranial_angle_deg: 45.0  # largest angle between the captured and the registered cranial direction, deg
    max_landmark_rms_mm: 15.0  # largest RMS distance of the landmark captures from their registered MRI points, mm: past it the registration and the captures name different places (measured on the twin, captures on the skin: up to 5.4 mm with every error source, 7.5-9.7 mm with the spine flexed 8 deg per level, 42-57 mm for registrations a level off)
    alternatives: true  # refine and score alternative hypotheses (rolls, flip, one-level shifts) of the registration
    take_better_alternative: true  # a robust registration takes a distinct hypothesis the landmarks do not rule out when it fits clearly better, and is verified again
    alternative_roll_deg: 20.0  # roll (each way) of the rolled hypotheses, deg
    alternative_margin: 0.05  # a distinct hypothesis whose score is within this of the registration's makes it ambiguous (fraction of the sweep)
    alternative_score_mm: 2.0  # a sweep point within this of the MRI surface counts to a hypothesis' score, mm
    min_separation_mm: 2.0  # hypotheses whose targets differ less are the same answer, mm
    consistency_tol_mm: 1.5  # a detected edge and the MRI's bone in the image plane agree within this depth, mm
    min_explained_edges: 0.5  # smallest fraction of the frame's detected edge columns the MRI's bone explains
    min_explained_bone: 0.4  # smallest fraction of the MRI's bone columns in the image the detected edges explain
    min_consistency_columns: 20  # fewer edge (or MRI bone) columns leave a frame unverified
    max_surface_offset_mm: 0.06  # largest mean signed distance of the registered ultrasound points to the MRI's bone surface, mm: past it the two disagree on the bone's size (lpguide.integrity.surface; measured on the twin: within 0.036 mm of zero when the MRI's bone is right and guidance is shown, +0.084 to +0.095 mm when the segmentation is 1.2 mm small)
  error_model:
    calibration_sigma_mm: null  # probe calibration error, translation per axis, mm (null: as the session's calibration states it, else 0.5)
    calibration_sigma_deg: null  # probe calibration error, rotation per axis about the probe face, deg (null: as the session's calibration states it, else 0.5)
    in_plane_sigma_mm: 0.3  # in-plane error per axis after a frame's in-plane refinement, mm
    in_plane_step_share: 0.5  # share of a frame's in-plane refinement step at a target counted as that target's in-plane error, per axis (one standard deviation): the step is where the filter and the frame's edges disagree, and either may be the wrong one
    sound_speed_sigma: 0.01  # relative error of the scanner's 1540 m/s against the tissue's mean speed of sound along the beam (one standard deviation): soft tissue runs from about 1450 m/s (fat) to 1580 m/s (muscle) (Duck 1990, Physical Properties of Tissue; ICRU Report 61, 1998), so the image is stretched or squeezed in depth by a few percent. A frame's in-plane refinement, a rigid fit to its edges, cannot take a stretch up: each target is off by about this share of its distance from the edges' centroid, per in-plane axis. On 15 mm of fat at 1450 m/s over muscle at 1580 m/s (the safety matrix's sound-speed case, real-shape vertebrae) the in-plane rms z-scores are 1.29-1.33 along the array and 0.99-1.09 in depth at 0.01 with this prior alone (stretch_frames 0), 0.89-0.91 and 0.71-0.82 at 0.02, which costs the default twin most of its availability; at 0.01 with the stretch the frames measure (stretch_frames 20) 0.84-0.91 and 0.66-0.84, and the default twin keeps its availability (README, 'Is the bound honest, axis by axis?'); 0: the speed is known, as on a phantom of known speed
    stretch_frames: 20  # recent frames whose edges' measured stretch in depth against the MRI (a depth scale fitted beside the in-plane refinement's rigid motion) is pooled, as their median, into the speed-of-sound term: the stretch beyond the median's standard error joins sound_speed_sigma in quadrature, so a session whose tissue is measurably slower or faster than 1540 m/s is known less well than the prior says (the targets are not moved by it: a fat layer's offset in depth would then move them the wrong way); 0: the prior alone
    marker_sigma_mm: null  # tracker noise per marker and axis, mm (null: from the data's marker distances, else 0.2)
    jitter_frames: 8  # frames over which the drawn estimate's frame-to-frame jitter is measured and added to the bound: along the frame's normal as the frames that saw that direction measured it (else all of it), in its plane all of it unless the frame's in-plane refinement placed the targets (then its step counts instead; 0: not added)
    drift_settle_s: 10.0  # the patient's drift (carried on along a frame's normal while no frame sees that direction) is measured from where the estimate stood this long after the registration, over at least this long: the first frames' step corrects the registration and is not a drift (until then: the whole move since the registration), s
    unseen_move_share: 1.0  # share of the estimate's move along a frame's normal, since a frame (or the registration's sweep) last saw that direction, that counts as one standard deviation of the error out of the plane: sagittal frames place the spine laterally only through its shape, so a bias in what they see (the speed of sound, a calibration error) moves the estimate sideways unseen (0: not counted)
    erode: true  # draw only the paths that stay clear of bone under the predicted error
    split_sweep: true  # register the sweep's halves on their own: their difference joins the registration's prior and sets the least motion rate the filter allows for
    deformation_sigma: true  # when the guidance draws with the MRI deformed per vertebra, each target's move from the rigid registration counts as one standard deviation of its error (from a one-way sweep, patient motion during it deforms a rigid spine just as a posture change does)
  gate:
    min_fitness: 0.5  # registration fitness (inlier fraction) below this withholds
    max_rmse_mm: 2.0  # registration inlier RMSE above this withholds, mm
    max_frames_without_bone: 10  # more consecutive frames without bone edges withhold
    max_seconds_without_bone: 1.0  # longer without a frame with bone edges withholds, s
    max_jump_mm: 5.0  # a larger frame-to-frame move of the targets under world_T_mri withholds, mm
    max_jump_deg: 5.0  # a larger frame-to-frame rotation of world_T_mri withholds, deg
    recover_frames: 5  # consecutive good frames needed to show guidance again
    max_drift_mm: 15.0  # the targets moved farther from the registration withhold (re-register), mm
    max_drift_deg: 10.0  # world_T_mri turned farther from the registration withholds, deg
    max_predicted_error_mm: 2.0  # a larger predicted 95 % bound on the nearest target's error withholds, mm

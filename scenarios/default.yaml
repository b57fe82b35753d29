# lpguide scenario: every key with its default; see sim/scenario.py (SPEC).

seed: 0  # master seed; every random draw of the run is derived from it
phantom:
  name: kyoto-lp2a  # kyoto-lp2a | visible-human | ssm-mean | totalseg-ct | a mesh file path
  seed: null  # anatomical variation seed (kyoto-lp2a); null = nominal
  skin_depth_mm: 20.0  # skin to spinous tips (15-30 normal habitus, 50-80 obese)
  scoliosis_cobb_deg: 0.0  # lateral curve of the kyoto-lp2a spine, deg
  levels: null  # level names of a mesh file's parts, cranial first
placement:
  translation_mm: [0.0, 0.0, 900.0]  # world position of the mri origin, mm
  rotation_deg: [90.0, 0.0, 0.0]  # world_R_mri as extrinsic xyz Euler angles, deg
  random_translation_mm: 0.0  # extra seeded random translation up to this, mm
  random_rotation_deg: 0.0  # extra seeded random rotation up to this, deg
mri:
  voxel_mm: [0.293, 0.293, 1.0]  # MRI voxel size i, j, k in mm (thesis: 0.293 x 0.293 x 1.0)
  noise_sigma: 20.0  # Rician noise sigma (soft tissue reads 600, bone 1200)
  bias_field: 0.1  # bias field amplitude (fraction, +-)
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
tracking:
  marker_noise_mm: 0.15  # Gaussian noise per marker per axis, mm (Vicon static accuracy)
  rate_hz: 100.0  # tracker rate, Hz
  latency_ms: 0.0  # tracker clock offset against the video, ms
  occlusion_rate: 0.0  # fraction of marker samples occluded
protocol:
  frame_rate_hz: 0.5  # screen capture rate, frames/s (thesis: 0.5)
  registration_sweep: true  # run the horizontal registration sweep L1 -> L5
  landmark_captures: [L1, L2, L3, L4]  # levels with a landmark capture (thesis: L1-L4); [] = none
  dynamic_frames: 44  # frames of the vertical dynamic sweep (thesis: 44)
  pairing: latest  # pose for each frame: the thesis' latest sample, or interpolated
motion:
  drift_mm_per_min: 0.0  # slow patient drift, mm/min
  drift_deg_per_min: 0.0  # slow patient rotation, deg/min
  breathing_amplitude_mm: 0.0  # breathing motion amplitude, mm
  breathing_period_s: 4.0  # breathing period, s
pipeline:
  edge_method: auto  # bone edge method
  registration: robust  # registration variant (thesis: landmarks + point-to-point ICP; robust: + roll search, point-to-plane Tukey ICP on the visible surface)
  local_optimisation: 6dof  # per-frame refinement (in-plane: the thesis' Algorithm 1, carried; 6dof: a filter over a window of frames in 6 DoF, plus each frame's in-plane view)

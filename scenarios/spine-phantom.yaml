# spine-phantom: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
# The twin made like the real spine phantom of ../shared/data/plus-spine-us/SpinePhantomFreehand:
# its B-mode appearance fitted to that recording (ultrasound.appearance spine-phantom-fit: a bright,
# textured top layer 18 mm thick, strong attenuation, no fascia lines; README, "How real the twin's
# B-mode looks") on kyoto-lp2a with the spinous tips as shallow as the phantom's (10 mm under the
# skin), the anatomy that fit was made on. Everything else is the default (ideal tracking, probe
# calibration, sound speed and MRI): what the B-mode alone does to the pipeline.
phantom:
  skin_depth_mm: 10.0
ultrasound:
  appearance: spine-phantom-fit

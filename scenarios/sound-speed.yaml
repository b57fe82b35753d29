# sound-speed: differs from scenarios/default.yaml only in these keys; the rest take their defaults.
# The tissue is not at the 1540 m/s the scanner assumes: 15 mm of subcutaneous fat at about
# 1450 m/s (Duck 1990), and muscle below it at about 1580 m/s, so every echo is shown at the
# depth its travel time gives (no refraction). The truth stays the geometry.
ultrasound:
  fat_thickness_mm: 15.0
  fat_sound_speed_m_s: 1450.0
  tissue_sound_speed_m_s: 1580.0

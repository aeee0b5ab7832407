# Fault scene (issue 3): a start with unknown heading. The vessel starts well off to the west,
# turned 35 deg from facing the quay (the markers near the left edge of the image), and
# swings round to face the wall while approaching. Nothing may assume the nominal heading.
config: thesis
seed: 36
fps: 5.0
duration_s: 12.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -5.5, east_m: -2.6, yaw_deg: 35.0}
    - {t_s: 1.0,  north_m: -5.4, east_m: -2.5, yaw_deg: 34.0}
    - {t_s: 6.0,  north_m: -4.5, east_m: -1.0, yaw_deg: 10.0}
    - {t_s: 12.0, north_m: -3.2, east_m: 0.0,  yaw_deg: 0.0}
waves:
  roll_deg:  [{amplitude: 1.4, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]

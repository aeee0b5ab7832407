# Fault scene (issue 3): a hard turn at speed. The vessel runs along the quay at ~1.5 m/s
# heading east, swings round to face the wall at up to ~50 deg/s while still moving (the
# markers sweep across the image), approaches, then turns hard away to the west.
config: thesis
seed: 42
fps: 5.0
duration_s: 12.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -6.0, east_m: -4.5, yaw_deg: 60.0}
    - {t_s: 1.5,  north_m: -5.9, east_m: -2.3, yaw_deg: 45.0}
    - {t_s: 3.0,  north_m: -5.3, east_m: -0.4, yaw_deg: 0.0}
    - {t_s: 6.0,  north_m: -3.8, east_m: 0.3, yaw_deg: -5.0}
    - {t_s: 7.5,  north_m: -3.6, east_m: 0.1, yaw_deg: 0.0}
    - {t_s: 9.0,  north_m: -4.2, east_m: -0.8, yaw_deg: -45.0}
    - {t_s: 12.0, north_m: -5.0, east_m: -3.0, yaw_deg: -70.0}
waves:
  roll_deg:  [{amplitude: 1.4, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 0.8, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
photometric:
  exposure_s: 0.008
  exposure_samples: 3

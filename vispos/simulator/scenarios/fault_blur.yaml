# Fault scene (issue 3): motion blur. A 40 ms exposure while short, steep waves roll and yaw
# the hull quickly (up to ~15 deg/s) and the vessel sways: edges smear by several pixels.
config: thesis
seed: 41
fps: 5.0
duration_s: 12.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -6.0, east_m: -0.5, yaw_deg: 0.0}
    - {t_s: 6.0,  north_m: -4.2, east_m: 0.6, yaw_deg: 2.0}
    - {t_s: 12.0, north_m: -3.2, east_m: 0.0, yaw_deg: 0.0}
waves:
  roll_deg:  [{amplitude: 4.0, period_s: 2.1}]
  pitch_deg: [{amplitude: 2.5, period_s: 1.9}]
  yaw_deg:   [{amplitude: 3.0, period_s: 1.7}]
  heave_m:   [{amplitude: 0.06, period_s: 2.3}]
photometric:
  exposure_s: 0.04
  exposure_samples: 5

# Fault scene (issue 3): stereo skew. Every third right image is captured 60 ms after its
# left (a free-running trigger), and from 8 to 10 s every second right image is the one of
# the previous trigger, 200 ms early (a dropped trigger). frames.csv carries the true capture
# times. The vessel sways sideways at ~0.6 m/s, so a skewed pair triangulates far off.
config: thesis
seed: 33
fps: 5.0
duration_s: 14.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -6.5, east_m: -1.2, yaw_deg: 2.0}
    - {t_s: 4.0,  north_m: -5.5, east_m: 1.2,  yaw_deg: -2.0}
    - {t_s: 8.0,  north_m: -4.5, east_m: -1.0, yaw_deg: 2.0}
    - {t_s: 12.0, north_m: -3.8, east_m: 1.0,  yaw_deg: -1.0}
    - {t_s: 14.0, north_m: -3.6, east_m: 0.8,  yaw_deg: -1.0}
waves:
  roll_deg:  [{amplitude: 1.5, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.5, period_s: 3.1}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
faults:
  timing:
    - {kind: skew, t_s: 0.0, until_s: 14.0, every: 3, offset_s: 0.06}
    - {kind: skew, t_s: 8.0, until_s: 10.0, every: 2, offset_s: -0.2}

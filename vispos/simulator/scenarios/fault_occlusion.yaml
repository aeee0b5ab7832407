# Fault scene (issue 3): one marker occluded for a while. A fender hanging from the quay
# covers marker 2 completely from 1.5 s to 4.5 s, then half of it (its right half: the
# detector may find a cut marker or nothing) until 6 s; marker 1 stays in view throughout.
config: thesis
seed: 39
fps: 5.0
duration_s: 12.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -5.5, east_m: 0.0, yaw_deg: 0.0}
    - {t_s: 6.0,  north_m: -4.0, east_m: 0.2, yaw_deg: 2.0}
    - {t_s: 12.0, north_m: -3.0, east_m: -0.1, yaw_deg: -1.0}
waves:
  roll_deg:  [{amplitude: 1.4, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
faults:
  occluders:
    - {center_ned_m: [-0.25, 0.4, -1.0], width_m: 0.5, height_m: 0.6, albedo: 0.12, t_s: 1.5, until_s: 4.5}
    - {center_ned_m: [-0.25, 0.6, -1.0], width_m: 0.25, height_m: 0.6, albedo: 0.12, t_s: 4.5, until_s: 6.0}

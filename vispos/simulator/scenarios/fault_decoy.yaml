# Fault scene (issue 3): decoys. Unmapped ids 7 and 12 hang beside the mapped markers, and
# mapped id 2 is printed a second time at 0.7x its size 1.6 m west; while a moored boat's
# fender hides the real marker 2 (3-6.5 s) only the wrong-size copy of id 2 is in view.
config: thesis
seed: 32
fps: 5.0
duration_s: 14.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -7.0, east_m: 0.0, yaw_deg: 0.0}
    - {t_s: 7.0,  north_m: -4.5, east_m: -0.3, yaw_deg: -3.0}
    - {t_s: 14.0, north_m: -3.0, east_m: 0.1, yaw_deg: 1.0}
waves:
  roll_deg:  [{amplitude: 1.2, period_s: 4.1}]
  pitch_deg: [{amplitude: 0.9, period_s: 3.4}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.6}]
  heave_m:   [{amplitude: 0.03, period_s: 3.7}]
faults:
  extra_markers:
    - {id: 7,  size_m: 0.2628, center_ned_m: [0.0, 1.4, -1.0]}
    - {id: 12, size_m: 0.20,   center_ned_m: [0.0, -1.0, -1.6]}
    - {id: 2,  size_scale: 0.7, center_ned_m: [0.0, -1.6, -0.9]}   # mapped id, wrong size
  occluders:
    - {center_ned_m: [-0.15, 0.4, -1.0], width_m: 0.45, height_m: 0.5, albedo: 0.15, t_s: 3.0, until_s: 6.5}

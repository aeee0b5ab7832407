# Long-range scene (issue 24): the thesis rig, waves and light, approaching from 18.5 m to 9.3 m
# at ~0.6 m/s, cameras aimed at the wall. Two 0.26 m markers 0.8 m apart: at 15-18 m the heading
# rests on their depth difference (a few degrees a frame). Markers 10 -> 20 px; the learned
# detector helps beyond ~15 m (bench/long_range.py turns it on).
extends: thesis
seed: 2401
duration_s: 16.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -18.5, east_m: 0.10, yaw_deg: 0.0}
    - {t_s: 1.0,  north_m: -18.2, east_m: 0.10, yaw_deg: 0.0}
    - {t_s: 15.0, north_m: -9.5,  east_m: 0.30, yaw_deg: 1.0}
    - {t_s: 16.0, north_m: -9.3,  east_m: 0.30, yaw_deg: 1.0}

# Fault scene (issue 3): a teleport. After 2.5 s of frames the stream stalls for 2 s (not
# long enough to go lost); meanwhile the vessel is somewhere else: 2.5 m east and 1.5 m
# further out, turned by 15 deg. The first frames after the stall see both markers from the
# new place: every fix disagrees with the (coasted) state, so the gate alone would lock it out.
config: thesis
seed: 35
fps: 5.0
duration_s: 10.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0, north_m: -5.0, east_m: -0.9, yaw_deg: 5.0}
    - {t_s: 2.6, north_m: -4.8, east_m: -0.8, yaw_deg: 5.0}
    - {t_s: 3.0, north_m: -6.5, east_m: 1.6, yaw_deg: -10.0, teleport: true}
    - {t_s: 10.0, north_m: -4.5, east_m: 1.0, yaw_deg: -8.0}
waves:
  roll_deg:  [{amplitude: 1.2, period_s: 4.3}]
  pitch_deg: [{amplitude: 0.8, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
faults:
  timing:
    - {kind: drop, t_s: 2.5, until_s: 4.5}

# Fault scene (issue 3): dropped frames and a stall. Single frames go missing now and then,
# the right camera drops out for a second, and from 2.4 s to 5.4 s no frames arrive at all
# (a 3 s stall: the filter coasts, goes lost, and must come back when frames return).
config: thesis
seed: 34
fps: 5.0
duration_s: 14.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -7.5, east_m: 0.2, yaw_deg: 0.0}
    - {t_s: 7.0,  north_m: -5.0, east_m: 0.6, yaw_deg: 3.0}
    - {t_s: 14.0, north_m: -3.0, east_m: 0.0, yaw_deg: -1.0}
waves:
  roll_deg:  [{amplitude: 1.4, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.2, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
faults:
  timing:
    - {kind: drop, t_s: 0.6, until_s: 2.4, every: 4}          # isolated dropped frames
    - {kind: drop, t_s: 2.4, until_s: 5.4}                    # the stall
    - {kind: drop_right, t_s: 6.0, until_s: 7.0}              # right camera missing
    - {kind: drop, t_s: 8.0, until_s: 14.0, every: 5}

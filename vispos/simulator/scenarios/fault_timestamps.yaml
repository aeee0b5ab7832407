# Fault scene (issue 3): bad timestamps. Some frames are delivered twice (same images, same
# timestamps), some after the next one (non-monotonic timestamps), and a clock glitch stamps a
# few frames 0.4 s late and one 0.3 s early (jumping timestamps; their images are of the true
# capture time). The vessel moves at ~0.5 m/s, so a frame at the wrong time is 15-20 cm off.
config: thesis
seed: 38
fps: 5.0
duration_s: 14.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -7.0, east_m: -0.8, yaw_deg: 2.0}
    - {t_s: 7.0,  north_m: -4.6, east_m: 0.8, yaw_deg: -2.0}
    - {t_s: 14.0, north_m: -3.0, east_m: 0.0, yaw_deg: 0.0}
waves:
  roll_deg:  [{amplitude: 1.4, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
faults:
  timing:
    - {kind: duplicate, t_s: 1.0, until_s: 5.0, every: 6}
    - {kind: swap, t_s: 1.5, until_s: 6.0, every: 7}
    - {kind: stamp_jump, t_s: 2.8, until_s: 3.2, offset_s: 0.4}
    - {kind: stamp_jump, t_s: 4.6, until_s: 4.8, offset_s: -0.3}
    - {kind: duplicate, t_s: 8.0, until_s: 12.0, every: 9}
    - {kind: swap, t_s: 9.0, until_s: 13.0, every: 6}
    - {kind: stamp_jump, t_s: 10.0, until_s: 10.2, offset_s: 0.5}

# A tiny scenario for fast tests: 3 s at 5 fps on the seed rig, drifting from 6 m to 5 m with waves.
# Keys as documented in thesis.yaml; everything not given takes its default.
config: thesis
seed: 7
fps: 5.0
t0_s: 1000.0
duration_s: 3.0
trajectory:
  waypoints:
    - {t_s: 0.0, north_m: -6.2, east_m: 0.1, yaw_deg: 0.0}
    - {t_s: 3.0, north_m: -5.2, east_m: 0.2, yaw_deg: 1.0}
waves:
  roll_deg:  [{amplitude: 1.5, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
photometric:
  gain_variation: [{amplitude: 0.05, period_s: 2.0}]

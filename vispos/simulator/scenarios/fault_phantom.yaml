# Fault scene (issue 3): a phantom. A second physical copy of mapped marker 1, same size,
# hangs 2.6 m further east on the quay, so the detector reports id 1 twice, once in the
# wrong place. The vessel approaches
# from ~8 m to ~3 m with waves. Keys as documented in thesis.yaml (faults: see README).
config: thesis
seed: 31
fps: 5.0
duration_s: 14.0
trajectory:
  heading_of: left_camera        # aims the cameras the same way on any rig
  waypoints:
    - {t_s: 0.0,  north_m: -8.2, east_m: 0.3, yaw_deg: 0.0}
    - {t_s: 6.0,  north_m: -5.6, east_m: 0.5, yaw_deg: 3.0}
    - {t_s: 12.0, north_m: -3.4, east_m: 0.2, yaw_deg: -2.0}
    - {t_s: 14.0, north_m: -3.2, east_m: 0.2, yaw_deg: -2.0}
waves:
  roll_deg:  [{amplitude: 1.5, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
faults:
  extra_markers:
    - {id: 1, center_ned_m: [0.0, 2.6, -1.0]}     # size: the mapped one's (a faithful copy)

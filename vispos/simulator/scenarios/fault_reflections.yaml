# Fault scene (issue 3): strong water reflections. Calm, glassy water (little ripple) mirrors
# the quay and both markers at 80 % reflectance, so upside-down, mirrored copies of the markers
# sit in the image below the real ones; close in they come into full view.
config: thesis
seed: 37
fps: 5.0
duration_s: 12.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -4.2, east_m: 0.1, yaw_deg: 0.0}
    - {t_s: 6.0,  north_m: -2.6, east_m: 0.3, yaw_deg: 2.0}
    - {t_s: 12.0, north_m: -4.5, east_m: -0.1, yaw_deg: -1.0}
waves:
  roll_deg:  [{amplitude: 0.8, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.5, period_s: 3.6}]      # pitching down brings the mirror images in
  yaw_deg:   [{amplitude: 0.8, period_s: 5.3}]
  heave_m:   [{amplitude: 0.02, period_s: 3.9}]
photometric:
  water_albedo: 0.04
reflections:
  enabled: true
  reflectance: 0.8
  ripple_rad: 0.0015
  ripple_scale_m: 1.5
  ripple_speed_mps: 0.1

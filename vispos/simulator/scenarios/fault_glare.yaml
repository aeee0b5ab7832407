# Fault scene (issue 3): glare and low contrast. Overcast, dim light (white at ~110 DN),
# weathered grey markers (ink 0.22, paper 0.6) and noisy, and a sun glint that drifts across
# the markers and saturates part of the image from 1 s to 6 s; the right camera gets its own.
config: thesis
seed: 40
fps: 5.0
duration_s: 12.0
trajectory:
  heading_of: left_camera
  waypoints:
    - {t_s: 0.0,  north_m: -6.0, east_m: 0.0, yaw_deg: 0.0}
    - {t_s: 6.0,  north_m: -4.2, east_m: 0.3, yaw_deg: 2.0}
    - {t_s: 12.0, north_m: -3.0, east_m: 0.0, yaw_deg: 0.0}
waves:
  roll_deg:  [{amplitude: 1.4, period_s: 4.3}]
  pitch_deg: [{amplitude: 1.0, period_s: 3.6}]
  yaw_deg:   [{amplitude: 1.0, period_s: 5.3}]
  heave_m:   [{amplitude: 0.03, period_s: 3.9}]
photometric:
  white_dn: 110.0
  noise_sigma_dn: 3.0
  shot_noise_dn: 0.025
  ink_albedo: 0.22
  paper_albedo: 0.6
faults:
  glare:
    - {camera: left, u_frac: 0.35, v_frac: 0.35, radius_frac: 0.08, peak_dn: 220, drift_frac_per_s: [0.06, 0.02], t_s: 1.0, until_s: 6.0}
    - {camera: right, u_frac: 0.7, v_frac: 0.45, radius_frac: 0.12, peak_dn: 120, drift_frac_per_s: [-0.05, 0.0], t_s: 1.0, until_s: 6.0}
    - {camera: both, u_frac: 0.5, v_frac: 0.2, radius_frac: 0.5, peak_dn: 40}    # veiling glare all along

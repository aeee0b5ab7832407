# Long-range scene at dusk (issue 24): long_range from 20 m, dim light (white ~110 DN), weathered
# markers, more noise and a veiling glare (fault_glare's photometry, without its glints).
extends: long_range
seed: 2402
duration_s: 18.0
trajectory:
  waypoints:
    - {t_s: 0.0,  north_m: -20.5, east_m: -0.20, yaw_deg: -1.0}
    - {t_s: 1.0,  north_m: -20.2, east_m: -0.20, yaw_deg: -1.0}
    - {t_s: 17.0, north_m: -10.5, east_m: 0.20, yaw_deg: 1.0}
    - {t_s: 18.0, north_m: -10.3, east_m: 0.20, yaw_deg: 1.0}
photometric:
  white_dn: 110.0
  noise_sigma_dn: 3.0
  shot_noise_dn: 0.025
  ink_albedo: 0.22
  paper_albedo: 0.6
faults:
  glare:
    - {camera: both, u_frac: 0.5, v_frac: 0.2, radius_frac: 0.5, peak_dn: 40}

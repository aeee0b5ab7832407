# vispos configuration: a second rig, unlike the seed's (issue 3), for running every scene on
# another geometry: 1024x768 cameras with ~4 mm lenses (fx 600 px), a 0.40 m baseline, the
# camera pair yawed 20 deg to starboard in the body and mounted higher, and three markers of
# two sizes (0.20 m and 0.35 m) in DICT_5X5_100. Every key is documented in config/thesis.yaml;
# keys left out take their defaults.

cameras:
  left:
    size_px: [1024, 768]
    K: [[600.0, 0.0, 515.0], [0.0, 600.5, 381.0], [0.0, 0.0, 1.0]]
    D: [-0.035, 0.011, 0.0003, -0.0002, 0.0]
  right:
    size_px: [1024, 768]
    K: [[602.0, 0.0, 509.0], [0.0, 602.0, 386.5], [0.0, 0.0, 1.0]]
    D: [-0.032, 0.010, -0.0002, 0.0003, 0.0]

stereo:
  R: [[0.999995, 0.0008, 0.0030], [-0.0008, 0.9999997, -0.0005], [-0.0030, 0.0005, 0.999995]]
  T_m: [-0.40, 0.002, 0.001]
  max_skew_s: 0.005

mount:
  left_cam_in_body_m: [0.5, 0.1, -0.8]
  # the forward-looking camera axes turned 20 deg to starboard about the body z (down) axis:
  # Rz(20 deg) @ [[0,0,1],[1,0,0],[0,1,0]]; optical axis = body [cos 20, sin 20, 0]
  R_body_from_left_cam: [[-0.3420201433, 0.0, 0.9396926208],
                         [0.9396926208, 0.0, 0.3420201433],
                         [0.0, 1.0, 0.0]]

aruco:
  dictionary: DICT_5X5_100
  corner_refinement: edge_fit

markers:
  - {id: 1, size_m: 0.20, center_ned_m: [0.0, -0.45, -1.05], facing_deg: 180.0}
  - {id: 2, size_m: 0.20, center_ned_m: [0.0, 0.40, -1.0], facing_deg: 180.0}
  - {id: 4, size_m: 0.35, center_ned_m: [0.0, 1.30, -1.60], facing_deg: 180.0}

datum:
  lat_deg: 59.9075
  lon_deg: 10.7430
  alt_m: 0.0

# vispos configuration for data/vispos_sample_quay (an independent renderer's rig:
# 1280x1024 stereo, 0.62 m baseline, three 0.2628 m DICT_4X4_50 markers on a wall at north = 0).
# Values copied from the recording's rig.json. Every key is documented in config/thesis.yaml;
# keys left out take their defaults.

cameras:
  left:
    size_px: [1280, 1024]
    K: [[732.4, 0.0, 636.9], [0.0, 732.1, 515.2], [0.0, 0.0, 1.0]]
    D: [-0.018, 0.004, -0.0003, 0.0002, 0.0]
  right:
    size_px: [1280, 1024]
    K: [[728.8, 0.0, 644.0], [0.0, 728.9, 506.7], [0.0, 0.0, 1.0]]
    D: [-0.023, 0.007, 0.0005, -0.0004, 0.0]

stereo:
  R: [[0.99999, 0.0012, -0.0041], [-0.0012, 0.999999, 0.0009], [0.0041, -0.0009, 0.99999]]
  T_m: [-0.6211, -0.0015, -0.0022]
  max_skew_s: 0.005                # the recording is hardware-synchronised (skew 0)

mount:
  left_cam_in_body_m: [0.1, -0.31, -0.55]
  R_body_from_left_cam: [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]

aruco:
  dictionary: DICT_4X4_50
  corner_refinement: edge_fit

markers:
  - {id: 3, size_m: 0.2628, center_ned_m: [0.0, -1.2, -0.85], facing_deg: 180.0}
  - {id: 4, size_m: 0.2628, center_ned_m: [0.0, -0.4, -0.85], facing_deg: 180.0}
  - {id: 5, size_m: 0.2628, center_ned_m: [0.0, 0.8, -0.75], facing_deg: 180.0}

datum: {lat_deg: 63.4305, lon_deg: 10.3951, alt_m: 0.0}

outputs:
  mavlink:
    url: udp:127.0.0.1:14550

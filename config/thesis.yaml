# vispos configuration: the seed rig of the 2020 NTNU thesis (two FLIR Blackfly S,
# 1280x1024, 3.5 mm lenses, ~0.62 m baseline, two 0.2628 m DICT_4X4_50 markers
# 0.8 m apart on a quay wall). Every key is shown with its default where it has one.
# Units are in the key names; frames: dock = local NED at the datum, body = FRD,
# camera = OpenCV (x right, y down, z forward).

cameras:
  left:
    size_px: [1280, 1024]          # image width, height (px)
    K: [[729.0, 0.0, 640.5],       # intrinsic matrix (px): fx, cx / fy, cy
        [0.0, 729.0, 511.5],
        [0.0, 0.0, 1.0]]
    D: [-0.021, 0.006, 0.0002, -0.0003, 0.0]   # OpenCV distortion k1 k2 p1 p2 [k3 [k4 k5 k6]]
  right:                           # omit for a mono rig (then omit `stereo` too)
    size_px: [1280, 1024]
    K: [[731.0, 0.0, 636.0],
        [0.0, 731.0, 514.0],
        [0.0, 0.0, 1.0]]
    D: [-0.019, 0.005, -0.0002, 0.0002, 0.0]

stereo:
  # Right camera w.r.t. left, x_right = R x_left + T, exactly as cv2.stereoCalibrate returns.
  R: [[0.99999, 0.0010, -0.0040],
      [-0.0010, 0.999999, 0.0008],
      [0.0040, -0.0008, 0.99999]]
  T_m: [-0.62, 0.0, 0.0]           # metres (left camera frame)
  max_skew_s: 0.005                # default 0.005; a pair whose capture times differ more gives mono fixes only

mount:
  left_cam_in_body_m: [0.2, -0.31, -0.6]   # left camera centre in body FRD (m)
  # Rotation taking left-camera axes to body axes (camera looking forward, level).
  # Default: [[0,0,1],[1,0,0],[0,1,0]].
  R_body_from_left_cam: [[0.0, 0.0, 1.0],
                         [1.0, 0.0, 0.0],
                         [0.0, 1.0, 0.0]]

aruco:
  dictionary: DICT_4X4_50          # OpenCV predefined dictionary name (DICT_4X4_50 ... DICT_APRILTAG_36h11)
  # Corner refinement, chosen by measurement (bench/corners.py, on the independent sample
  # recording: median corner error vs exact projection, px):
  #   edge_fit (default): straight lines fitted to sub-pixel edge points of the four sides
  #                 (undistorted), corners at their intersections; unbiased, 0.17 px.
  #   apriltag_roi: AprilTag refinement on a crop around each marker, minus AprilTag's
  #                 +0.5 px pixel-centre offset; unbiased, 0.37 px, ~2 ms per marker.
  #   subpix:       cv2.cornerSubPix with a window scaled to the marker cell; 0.8 px.
  #   none:         raw contour corners, ~0.6 px inward (ranges come out long); 0.7 px.
  corner_refinement: edge_fit
  # Corner noise (1 sigma per pixel coordinate) propagated into every fix covariance:
  #   adaptive (default): edge_noise_scale x the edge-fit's own noise estimate (the scatter of
  #             the edge points about the fitted sides), at least corner_sigma_min_px; follows
  #             image quality. Needs edge_fit corners (other refinements use corner_sigma_px).
  #   fixed:    corner_sigma_px for every corner.
  corner_noise: adaptive
  corner_sigma_px: 0.15            # default 0.15 (px); measured ~0.13 on the independent sample renders
  edge_noise_scale: 5.0            # default 5.0; real corner error / edge-fit noise (4.3-5.8 on two renderers)
  corner_sigma_min_px: 0.03        # default 0.03 (px); floor of the adaptive sigma
  max_reproj_px: 2.0               # default 2.0; a fix whose RMS reprojection error is larger is dropped (counted)
  min_marker_px: 12.0              # default 12; markers with a shorter side (px) are ignored (too small to trust)

markers:                           # the surveyed marker map
  - id: 1                          # ArUco id in `aruco.dictionary`
    size_m: 0.2628                 # side of the black square (m)
    center_ned_m: [0.0, -0.4, -1.0]  # marker centre in the dock frame (m)
    facing_deg: 180.0              # azimuth of the outward normal (towards a viewer), clockwise from north
  - id: 2
    size_m: 0.2628
    center_ned_m: [0.0, 0.4, -1.0]
    facing_deg: 180.0

datum:                             # geodetic position of the dock-frame origin
  lat_deg: 63.4305
  lon_deg: 10.3951
  alt_m: 0.0

filter:
  # Process noise (1-sigma spectral densities of white noise driving the motion model).
  accel_noise_mps2: 0.4            # default 0.4; horizontal acceleration (a docking stop is ~0.5 m/s^2)
  yaw_accel_noise_radps2: 0.05     # default 0.05; yaw acceleration (waves turn the hull)
  # Heave, roll and pitch revert to the waterline and level trim (Ornstein-Uhlenbeck):
  down_mean_m: 0.0                 # default 0; mean down of the body origin (0 = at the waterline)
  heave_sigma_m: 0.05              # default 0.05; 1-sigma heave amplitude
  heave_time_s: 2.0                # default 2; heave correlation time
  tilt_sigma_rad: 0.05             # default 0.05 (~3 deg); 1-sigma roll/pitch amplitude from waves
  tilt_time_s: 1.5                 # default 1.5; roll/pitch correlation time
  gyro_noise_radps: 0.003          # default 0.003; autopilot yaw-rate noise (attitude.csv / ATTITUDE)
  gyro_bias_noise_radps2: 0.0001   # default 1e-4; yaw-rate bias random walk
  attitude_tilt_sigma_rad: 0.006   # default 0.006; autopilot roll/pitch 1-sigma
  use_attitude: true               # default true; fuse autopilot roll/pitch and yaw rate when present
  use_compass_yaw: false           # default false; the compass yaw near steel quays can be off by degrees
  compass_sigma_rad: 0.1           # default 0.1; its 1-sigma when use_compass_yaw is true
  # Which fixes the filter fuses when several come from the same corners:
  #   per_marker (default): each marker's stereo fix (mono where there is no stereo), all of one
  #               capture time in one iterated update; the multi fix only initialises.
  #   multi:      the frame's multi-marker pose (needs two or more markers in view).
  fuse: per_marker
  gate_probability: 0.9999         # default 0.9999; chi-square gate: fixes with NIS above its quantile are rejected
  fix_noise_scale: 1.0             # default 1.0; multiplies every fix covariance (tuning knob)
  init_max_pos_sigma_m: 0.5        # default 0.5; only initialise from a fix whose position sigma is below this
  init_wait_for_multi_s: 2.0       # default 2.0; prefer a multi-marker fix for initialisation for this long
  lockout_frames: 3                # default 3; this many frames of mutually consistent multi-marker fixes,
                                   # all rejected by the gate, re-initialise the filter (reset_counter + 1)
  history_s: 1.0                   # default 1.0; late inputs up to this much older than the newest are fused
                                   # in time order (rewind and replay); older ones get a too_late record
  coast_after_s: 0.5               # default 0.5; no accepted fix for this long -> status "coasting"
  lost_after_s: 3.0                # default 3.0; no accepted fix for this long -> "lost": output stops

outputs:
  mavlink:
    enabled: true                  # default true
    url: udp:127.0.0.1:14550       # default udp:127.0.0.1:14550; any transport URL (see nmea.url)
    system_id: 1                   # default 1; MAVLink system id of the vehicle
    component_id: 197              # default 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    target_system: 1               # default 1; the autopilot's system id (origin, and whose
                                   # HEARTBEAT/ATTITUDE/GPS_GLOBAL_ORIGIN are read)
    profile: ardupilot             # default ardupilot (VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE);
                                   # px4 = ODOMETRY (LOCAL_FRD/BODY_FRD, w-x-y-z quaternion)
  nmea:                            # NMEA 0183 GPS sentences (ArduPilot GPS_TYPE=5, gpsd, chart plotters)
    enabled: false                 # default false
    url: udp:127.0.0.1:10110       # default udp:127.0.0.1:10110; also udp-broadcast:ADDR:PORT,
                                   # tcp-server:HOST:PORT (many readers), tcp:HOST:PORT,
                                   # serial:DEVICE:BAUD (e.g. serial:/dev/ttyUSB0:38400)
    talker: GP                     # default GP; two-character talker id (GP, GN, II, ...)
    sentences: [GGA, RMC, VTG, HDT, GST]  # default these five, sent in this order; ZDA also allowed
    max_rate_hz: 10.0              # default 10; at most this many sentence sets per second of
                                   # capture time (skipped estimates are dropped, never sent late)
    lost_policy: silent            # default silent; while init/lost: silent = send nothing,
                                   # invalid = GGA/RMC/VTG with the time, no position, "no fix"
    utc_offset_s: 0.0              # default 0 (the capture clock is UNIX time); UTC minus capture
                                   # clock in s, e.g. for a recording whose clock starts at 0

daemon:                            # `vispos daemon` only (the vessel service; `vispos run` ignores it).
                                   # Relative paths are relative to this file's directory.
  sources:                         # where each camera's frames come from; left required, right for stereo
    left:
      kind: device                 # device | gstreamer | url | file | recording:
                                   #   device:    V4L2 camera; location = index (0) or path (/dev/video0)
                                   #   gstreamer: location = pipeline string ending in appsink (needs an
                                   #              OpenCV built with GStreamer; the pip wheel has none)
                                   #   url:       location = rtsp://, rtsps://, http:// or https:// stream
                                   #   file:      location = video file, played in real time at its frame rate
                                   #   recording: location = FORMATS recording directory (frames.csv; this
                                   #              camera plays its column), at its own timestamps
      location: 0                  # prefer a stable path such as /dev/v4l/by-id/usb-...-video-index0
                                   # (indices can change between boots)
      loop: false                  # default false; file/recording: start again at the end (else the
                                   # camera ends; when every camera has ended the daemon exits 0)
      fps: null                    # default null; device: frame rate to request; file: override the file's
      fourcc: null                 # default null; device: pixel format to request, e.g. GREY, Y800, MJPG
      timestamps: driver           # default driver: capture time from the driver (V4L2 buffer time,
                                   # stream timestamps), falling back to arrival when unusable (counted);
                                   # arrival: the time the frame reached us. Files/recordings: their schedule
      queue_frames: 4              # default 4; frames waiting for pairing; when full the oldest is dropped
    right:                         # omit for a mono rig; same keys as left
      kind: device
      location: 1
  vision_threads: 1                # default 1; frames detected in parallel. On 2 idle cores
                                   # (bench/throughput.py) 1 thread sustains 12 fps stereo at ~45 ms
                                   # capture -> message, 2 threads 15 fps at ~90 ms: raise it for faster
                                   # cameras or more cores
  pair_wait_s: 0.1                 # default 0.1; how long an image waits for its stereo partner before it
                                   # goes on alone (mono); pairs match within stereo.max_skew_s
  stall_timeout_s: 1.0             # default 1.0; no frame from any camera for this long -> "stalled" (no
                                   # output until frames return; logged and in the status)
  max_output_latency_s: 0.5        # default 0.5; an estimate older than this (capture -> send) is withheld
  reconnect_first_s: 0.5           # default 0.5; first retry delay of a failed camera, doubling up to
  reconnect_max_s: 8.0             # default 8.0
  status_file: /run/vispos/status.json   # default /run/vispos/status.json; read by `vispos status`
  status_period_s: 1.0             # default 1.0; how often the status file is rewritten
  hung_thread_s: 10.0              # default 10; a thread silent this long stops the systemd watchdog pings
                                   # (systemd then restarts the service)
  logs:
    dir: /var/log/vispos           # default /var/log/vispos: fixes.jsonl, filtered.jsonl, events.log
    max_file_mb: 64.0              # default 64; rotate a log at this size ...
    max_file_age_s: 86400.0        # default 86400 (a day); ... or this age (fixes.<UTC start>.jsonl)
    keep_files: 30                 # default 30; rotated files kept per log (oldest deleted)
  record:                          # optional frame recording in the FORMATS layout (replay with vispos run)
    enabled: false                 # default false
    dir: /var/lib/vispos/recordings  # default /var/lib/vispos/recordings; one <UTC start>/ directory per run
    every_n_frames: 1              # default 1; record every n-th frame
    min_free_mb: 1024.0            # default 1024; below this much free disk recording stops (the daemon goes on)
    queue_frames: 8                # default 8; frames waiting to be written; when full the oldest is dropped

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

mount:                             # measured on the vessel; `vispos calibrate --mount-xyz-m X,Y,Z
                                   # --mount-rpy-deg ROLL,PITCH,YAW` writes both keys from the
                                   # measured offsets and mount angles (README, vispos calibrate)
  left_cam_in_body_m: [0.2, -0.31, -0.6]   # left camera centre in body FRD (m)
  # Rotation taking left-camera axes to body axes (camera looking forward, level).
  # Default: [[0,0,1],[1,0,0],[0,1,0]].
  R_body_from_left_cam: [[0.0, 0.0, 1.0],
                         [1.0, 0.0, 0.0],
                         [0.0, 1.0, 0.0]]

aruco:
  dictionary: DICT_4X4_50          # OpenCV predefined dictionary: DICT_{4X4,5X5,6X6,7X7}_{50,100,250,1000},
                                   # DICT_ARUCO_ORIGINAL, DICT_APRILTAG_{16h5,25h9,36h10,36h11},
                                   # DICT_ARUCO_MIP_36h12; any case, DICT_ prefix optional
  # Corner refinement, chosen by measurement (bench/corners.py, on the independent sample
  # recording: median corner error vs exact projection, px):
  #   edge_fit (default): straight lines fitted to sub-pixel edge points of the four sides
  #                 (undistorted), corners at their intersections; unbiased, 0.17 px.
  #   apriltag_roi: AprilTag refinement on a crop around each marker, minus AprilTag's
  #                 +0.5 px pixel-centre offset; unbiased, 0.37 px, ~2 ms per marker.
  #   subpix:       cv2.cornerSubPix with a window scaled to the marker cell; 0.8 px.
  #   none:         raw contour corners, ~0.6 px inward (ranges come out long); 0.7 px.
  corner_refinement: edge_fit
  # Small markers (mean side up to photometric_max_side_px, with edge_fit): the edge fit's
  # window, the optics' blur and the next bits' edges overlap and its corners lean (0.07-0.23
  # px rms against exact corners at 8-24 px on the long-range scenes, -0.1 px inward at dusk).
  # Their corners are then refined by the photometric fit of the whole marker: the id's known
  # pattern, blurred by a fitted Gaussian and averaged over each pixel, warped by a homography
  # onto the pixels within a quarter cell of the border, with the black level, the contrast and
  # the quiet zone's level fitted too (vispos/vision/photometric.py). 0.02-0.09 px rms on the
  # same markers and on the independent sample; ~1-5 ms a marker (it grows with the area).
  # Its corners carry their own sigma (the fit's covariance with the residual's variance and its
  # correlation between neighbouring pixels, raised once residual_min_fixes are in by what its
  # camera's mono fits of such corners show beyond their own sigma: the rms of 2 x residual /
  # the fit's sigma, a ratio; the square's scale widened by photometric_scale_factor below, or
  # where that is 1, for a mono fix, whose range rests on that scale, at least
  # corner_sigma_min_px) and correlation (kept when raised), which
  # replace the adaptive model below for them once the camera's fits have confirmed them
  # (until residual_min_fixes mono fits of its photometric corners are in, the edge-fit
  # model's sigma is their least),
  # and only where they agree with the edge fit's within both sigmas (chi-square, 8 dof,
  # 99.9 %: glare or an occluder that the pattern does not model moves them far). Where the
  # fit fails or disagrees the edge fit's corners stand.
  # 20 px is where the edge fit's own structure is gone (small_marker_px below); up to 40 px
  # the fit is still better than the edge fit's corners, but there the filter's covariance,
  # tuned on edge-fit corners, turns conservative (short fault scenes at 4-7 m: aided NEES
  # 0.70-0.97 against 0.80-1.76).
  photometric_max_side_px: 20.0    # default 20 (px of mean side; 0 = off)
  # The fit's covariance holds its corners' shifts (a stereo fix's centre and depth: error /
  # sigma 0.8-1.2 against exact corners on the long-range scenes) but not the square's scale
  # (all four corners out from the centre together: the mono range, the multi fix's depths):
  # 1.7-1.9 by day at 7-20 m on this rig, 1.1-1.4 on the second, 0.8-1.1 at dusk. The camera's
  # mono residuals cannot confirm that mode (a square's mono pose takes it up), nor can
  # anything else in a frame, so once the camera has confirmed the fit that mode's variance is
  # this factor times the fit's, never beyond the edge fit's model's. 4 covers the largest
  # measured (1.9^2); the multi fixes' centre NEES per dof at 12-20 m by day 2.6 -> ~0.8.
  photometric_scale_factor: 4.0    # default 4 (1 .. 100; 1 = the fit's own)
  # The cameras' 8-bit encoding: pixel = 255 (linear / 255)^(1 / image_gamma). The edge fit
  # and the photometric fit take an edge where a linear mix of black and white puts it; on an
  # encoded image (sRGB-like, 2.2: many USB and consumer cameras, most renderers' default
  # output) read as linear the edge fit's squares shrink and the photometric fit's grow, and
  # the mono headings lean (our long-range scenes rendered with gamma 2.2 and read as linear:
  # aided NEES 2.1, 12-20 m 11 cm against 3, one output outside its ellipse). Corners are
  # refined on the image taken back to linear with this (one lookup table, ~0.4 ms a 1280x1024
  # image); detection is not changed. `vispos check` says which value the markers support (its
  # encoding line). Machine-vision cameras with their gamma off are linear (1), as are our
  # renders and the independent sample.
  image_gamma: 1.0                 # default 1 (0.2 .. 5; 2.2 for an sRGB-encoding camera)
  # Corner noise (1 sigma per pixel coordinate) propagated into every fix covariance:
  #   adaptive (default): from the edge-fit's own noise estimate w (the scatter of the edge
  #             points about the fitted sides) and the border contrast C (grey levels):
  #             sqrt((edge_noise_scale * w * min(1, C / edge_contrast_ref)^edge_contrast_power)^2
  #                  + (edge_white_scale * w)^2), at least corner_sigma_min_px; follows
  #             image quality (noise, blur) without reading glare's lower contrast as noise.
  #             Needs edge_fit corners (other refinements use corner_sigma_px).
  #   fixed:    corner_sigma_px for every corner.
  corner_noise: adaptive
  corner_sigma_px: 0.15            # default 0.15 (px); measured ~0.13 on the independent sample renders
  edge_noise_scale: 5.0            # default 5.0; real corner error / edge-fit noise (4.3-5.8 on two renderers)
  corner_sigma_min_px: 0.03        # default 0.03 (px); floor of the adaptive sigma
  edge_contrast_ref: 90.0          # default 90 (grey levels); below this border contrast the non-white
                                   # part of the corner error stops growing with w; 0 = always scale * w
  edge_contrast_power: 1.5         # default 1.5; how fast that part falls below edge_contrast_ref (1 = as C;
                                   # 1.5 measured on the low-contrast glare scene: corner sigma = real error)
  edge_white_scale: 1.0            # default 1.0; real white-noise corner error / w (glare scenes: 1-1.5)
  edge_ramp_ref_px: 1.6            # default 1.6 (px); an edge ramp (half-length b, below) wider than this
                                   # raises w (noise over a gentler gradient) but not the non-white error:
                                   # that part is scaled by (edge_ramp_ref_px / b)^edge_ramp_power; 0 = off.
                                   # Sharp edges: b 1.0 (independent sample), 1.25 (our renderer)
  edge_ramp_power: 1.0             # default 1.0 (blurred corners on the fault scenes: sigma = real error)
  # Motion blur: the edge ramp's half-length b (sqrt(3) x the rms width of the widest side's
  # dark-to-bright gradient, px) beyond blur_onset x the edge fit's search half-window h
  # (0.7 cells, at most 6 px) adds blur_scale * (b - blur_onset * h) in quadrature to the
  # corner sigma: a ramp that fills the window pulls the fitted edge towards the rough
  # corner, which the scatter w does not show (hard-turn and blur scenes: 0.4-1.5 px off).
  blur_onset: 0.75                 # default 0.75 (of the search half-window)
  blur_onset_min_px: 2.5           # default 2.5 (px); the onset is never below this: the optics' own
                                   # symmetric ramp (1-2 px) fills a small marker's window harmlessly
  blur_scale: 1.0                  # default 1.0 (px of sigma per px of ramp beyond the onset; 0 = off)
  # Correlation of a marker's four corners: each corner is where two fitted sides meet, so
  # corners on one side move together along its normal. corner_end_correlation is the
  # correlation of the two ends of one fitted side: -0.5 for a least-squares line through
  # points spread along the whole side with independent noise; then the marker's common
  # shift and its scale, which the position and range of a fix rest on, have 1 + c = half the
  # variance independent corners would give, and its rotation 1 - c = 1.5x. Errors common to
  # a whole side (rendering, optics, JPEG) push c towards 0 and above. Measured against exact
  # projections (python bench/corner_modes.py): this rig's corners (our renderer) -0.53 (set
  # here: -0.5); the independent sample recording -0.36 (-0.22 on 20-40 px sides); the second
  # rig -0.07 on a low-noise scene. The default -0.3 hedges for a rig not measured.
  # 0 = independent corners. The learned detector's floor and the blur term are independent.
  # On small markers errors common to a side take over: the correlation fades from full at
  # 40 px sides to none at 20 px (plain ArUco mono range at 6-12 m, 16-32 px: rms(error /
  # own sigma) 1.25-1.34 with -0.5 everywhere, 1.04-1.14 independent).
  corner_end_correlation: -0.5     # default -0.3 (-0.9 .. 0.9); -0.5 measured for this rig
  # One observation's edge scatter w is a noisy estimate of the image noise (it varied 5x from
  # frame to frame on the independent JPEG sample); a w far below the running mean of its
  # camera and marker would claim a precision the corners do not have. w^2 is kept at or above
  # half that running mean (of w^2, this weight on the newest frame; 1 = off). The mean is of w
  # over the edge ramp's widening past edge_ramp_ref_px: a blurred frame's higher w does not
  # lift the next sharp frame's.
  edge_noise_smoothing: 0.3        # default 0.3
  # The non-white corner error (the edge_noise_scale x w part) learned per camera from its own
  # fits: a square's 4 corners under a 6-dof mono pose leave 2 dof of residual, and against
  # exact projections rms corner error / rms mono residual was 1.60 (independent JPEG sample),
  # 1.46-1.75 (this rig's fault scenes), 1.48-2.04 (second rig), while 5 x w was 0.76-1.42 x
  # the error over the same scenes (w changes with the view, the error hardly). Learned from
  # sharp (ramp <= edge_ramp_ref_px), well-contrasted (>= edge_contrast_ref) plain edge-fit
  # corners, and used for those once residual_min_fixes mono fits of the camera are in; a
  # blurred or low-contrast corner keeps the larger of it and the w-scaled value. The learned
  # value is the whole corner error: what stands for the w-scaled part is its remainder after
  # the white term (edge_white_scale x w, as on the fits it was learned from).
  residual_sigma_scale: 1.6        # default 1.6 (0 .. 10; 0 = always from w)
  residual_min_fixes: 20           # default 20 (mono fits of one camera before it is used)
  # Each marker's own fits, in each camera: their residual chi-square per dof (4 x rms^2 /
  # sigma^2, 2 dof) has a mean of 1 when the corner sigma is right, and the running mean over
  # its last residual_track_fits fits (5 fits of 1 to start from, less 2 standard errors)
  # scales that marker's corner variance, never below 1 nor above residual_track_max. Small
  # and dusk markers, whose edge fit has few points, are where the sigma above falls short
  # (long-range scenes: corner z^2 1.4-4.1 at 10-20 px, their residuals 1.05-2.6; with 20 the
  # dusk corners' z rms 1.96 -> 1.74 and 1.64 -> 1.33). Off by default: over 28 long-range
  # runs it lowered the aided NEES (10.4 -> 7.7) but not the outputs outside their ellipse
  # (80 -> 79 aided, 59 -> 68 unaided), and the near docking's NEES 1.26 -> 1.18
  # (docs/faults.md "Long range").
  residual_track_fits: 0           # default 0 (off; 20 = the last 20 fits)
  residual_track_max: 9.0          # default 9 (variance scale; 3 x the sigma at most)
  # Small markers: under small_marker_px (mean side) the corner sigma above is multiplied by
  # (small_marker_px / side) ** small_marker_power. A side of few pixels has few edge samples and
  # the fit's window and the optics' blur span much of it, so the scatter w misses what the
  # corners share; against exact corners at 10-20 px (long-range scenes, two rigs) the error was
  # 1.2-1.5 x the sigma without it, 1.0-1.1 with it (docs/faults.md "Long range").
  small_marker_px: 20.0            # default 20 (px; 0 = off)
  small_marker_power: 0.6          # default 0.6
  # Pixel locking: a sub-pixel corner's error is partly a function of where it falls on the
  # pixel grid, the same function in two cameras of one make. One corner's errors in the two
  # images then correlate by pixel_locking x cos(2 pi (x_left - x_right)) per coordinate: a far
  # marker on a row-aligned rig falls on the same rows in both images and its height does not
  # average out over the two cameras. Measured on our renderer (15 300 corners against exact
  # projections, both rigs): +0.6 at the same phase, -0.5 half a pixel apart (0.65 cos). On
  # the long-range scenes 0.65 brought the 12-20 m medians from 25.4 / 27.1 to 18.5 / 23.7 cm
  # (aided / unaided) without changing how many outputs fall outside their ellipse (16 / 15
  # -> 16 / 14); the docking's NEES 1.14 -> 1.40. Off by default: its size is the camera's and
  # the corner finder's (docs/faults.md "Long range").
  pixel_locking: 0.0               # default 0 (0 .. 0.95; 0 = the two images independent)
  max_reproj_px: 2.0               # default 2.0; a fix whose RMS reprojection error is larger is dropped (counted)
  min_marker_px: 8.0               # default 8; markers whose shortest side (px) is shorter are counted and ignored
                                   # (too small to decode reliably); docs/min_marker_px.md has the table it was chosen by

# Consistency checks on each frame's raw fixes before the filter (vispos/fixes/checks.py). A fix
# that fails one is logged and kept out of the filter with a gate record "check <name>: ...".
#   finite:    every value finite, covariances positive definite
#   reproj:    RMS reprojection error <= aruco.max_reproj_px
#   epipolar:  a stereo fix's right corners lie on their left corners' epipolar lines (chi2 on 4
#              dof within 2 x its `probability` quantile): else the images are not of one instant
#              (heave and pitch moved the marker across the lines) or the stereo calibration is off
#   size:      the stereo-triangulated square's side matches the marker's mapped size_m (a decoy
#              printed at another size, a reflection); fails every fix of that marker in the frame
#   agree:     mono left, mono right and stereo of one marker agree within their covariances, and
#              the multi pose predicts the stereo fixes of its markers (a solve on a wrong minimum)
#   map:       distances between the markers in view match the map (a phantom copy of an id)
#   (frames)   a duplicated timestamp skips the whole frame (counted); a clock jump is re-stamped
#   ippe:      the mono pose's two-fold ambiguity is resolved with the multi pose, the stereo
#              pose or the other camera; when none can, the fix is marked ambiguous (its heading
#              is then never used to initialise the filter)
checks:
  enabled: true                    # default true
  probability: 0.9999              # default 0.9999; chi-square quantile of the agreement tests
  size_min_rel_error: 0.05         # default 0.05; size mismatches below this fraction always pass
  agree_min_error_m: 0.02          # default 0.02 (m); per-marker disagreements below this always pass
  map_min_error_m: 0.05            # default 0.05 (m); marker-distance errors below this always pass
  # Precision: a per-marker (stereo or mono) fix whose own 1-sigma along its line of sight is
  # above this is kept out of the filter ("check precision: ..."): a marker seen a few pixels
  # large at range, honest but so imprecise that its 2-sigma tail is > 0.5 m off. Its corners
  # still serve the other checks and the multi-marker solve. Beside a precise fix of another
  # marker in the same frame it is fused instead, flagged "imprecise": that fix holds the range,
  # this one adds its bearing. 0 turns the check off.
  # bench/learned.py --sweep prints false fixes and range recall against it (0.25: 0 false
  # fixes there and the range goals kept; 0.26 and above let a 0.5 m-off dusk fix through).
  max_range_sigma_m: 0.25          # default 0.25 (m, >= 0)
  # Frame timestamps against the frame counter (frames.csv `index`): a frame stamped more than this
  # many frame periods from where the counter puts it is a clock glitch ("timestamp jump").
  # Dropped frames, late or swapped delivery pass; 3 frames agreeing on a new offset are a new
  # clock (a counter reset), not a glitch. 0 turns the check off.
  stamp_tolerance_periods: 0.5     # default 0.5
  stamp_repair: true               # default true; re-stamp a glitched frame from the counter (logged as an
                                   # event); false: skip it (counted as a bad frame)

tracking:                          # ROI tracking (vispos/vision/tracking.py, bench/tracking.py): find each marker
                                   # in a region predicted from its last detections instead of the full image
  enabled: true                    # default true (full frame rate: bench/pipeline.py); false = full-frame
                                   # detection on every image
  roi_scale: 2.0                   # default 2.0 (1.2-10); ROI size / predicted marker box, scaled about its centre
  roi_margin_px: 16.0              # default 16 (>= 12); added on every side of the ROI (px)
  motion_margin: 0.5               # default 0.5; extra margin, as a fraction of the predicted image motion
  full_search_every_frames: 15     # default 15; background full-frame search, every this many images per camera
                                   # (also when a tracked marker is lost, and while nothing is tracked)
  predict_entries: true            # default true; also search where untracked mapped markers should appear
                                   # (pose of a tracked marker + the marker map), so entering markers are found
  max_track_age_s: 1.0             # default 1.0; a track not updated for this long is dropped
  background_search: auto          # default auto; where the background-rate full-frame search runs:
                                   #   thread: in a thread of its own, the frame going on with its ROIs
                                   #     and the search started once the frame's estimate is out
                                   #     (a full search is ~12 ms of one frame's latency otherwise);
                                   #     what it finds is searched for in the next images' ROIs
                                   #   inline: in the frame, as a lost marker's search always is (the
                                   #     same result on every run); auto: thread in `vispos daemon`,
                                   #     inline in the offline commands

learned_detector:                  # learned proposals + ArUco decoding (vispos/vision/learned.py, bench/learned.py):
                                   # a small CNN says where markers may be; each place is upscaled and
                                   # must decode as a mapped id (the CNN cannot invent markers)
  enabled: false                   # default false; true = run it where plain detection misses markers
  model: ""                        # default "" = the packaged model; else an ONNX file made by
                                   # tools/train_detector.py (missing/unloadable: a warning, plain detection)
  every_frames: 5                  # default 5; run on every 5th image per camera (0 = only on a loss)
  recent_s: 2.0                    # default 2.0; also run when a marker seen this recently is missing
  threshold: 0.3                   # default 0.3; proposal score threshold (0-1)
  max_proposals: 8                 # default 8; at most this many proposals decoded per image
  min_marker_px: 8.0               # default 8; shortest side (px) a decoded marker may have
  sigma_scale: 1.5                 # default 1.5; its corner noise = this x the edge-fit noise on the
                                   # upscaled crop, in image px (lower resolution, larger covariance)
  sigma_floor_px: 0.09             # default 0.09 (px, >= 0); added in quadrature to that corner noise:
                                   # corners fitted on the cubic upscale err by ~0.1 px whatever the
                                   # noise (bench/learned.py honesty table: range error / own sigma
                                   # 1.02 day, 1.00 dusk with it; 1.76 / 1.11 without)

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
  yaw_accel_noise_radps2: 0.05     # default 0.05; yaw acceleration (waves turn the hull); without the
                                   # autopilot's gyro the filter learns the hull's from the multi fixes'
                                   # headings and uses it where larger (up to the aided maximum below)
  yaw_accel_noise_aided_radps2: 0.3  # default 0.3; while the autopilot's gyro is fused (an attitude sample in
                                   # the last 0.5 s) the yaw-acceleration noise follows the measured rate:
                                   # the change between two gyro samples, less the gyro noise, over their
                                   # interval, between yaw_accel_noise_radps2 and this maximum. A steady
                                   # heading keeps a small covariance; a hard turn is not gated away.
  # Heave, roll and pitch revert to the waterline and level trim (Ornstein-Uhlenbeck):
  down_mean_m: 0.0                 # default 0; mean down of the body origin (0 = at the waterline)
  heave_sigma_m: 0.03              # default 0.03; 1-sigma heave: the start of what adaptive_heave learns,
                                   # and, without the autopilot's attitude, what bounds the pitch
                                   # (markers in a row cannot tell pitch from heave, so nothing is
                                   # learned then): set it to your harbour's heave. 0.05 made the
                                   # unaided fault scenes conservative (NEES 0.97-2.41 against 1.25-2.65)
  adaptive_heave: true             # default true; learn the heave from the estimates where the markers
                                   # observe the height (aided): EM step towards (down - down_mean)^2 +
                                   # P_down after each fused frame, within 0.25..3 x heave_sigma_m
  heave_time_s: 2.0                # default 2; heave correlation time
  tilt_sigma_rad: 0.05             # default 0.05 (~3 deg); 1-sigma roll/pitch amplitude from waves
  tilt_time_s: 1.5                 # default 1.5; roll/pitch correlation time
  gyro_noise_radps: 0.003          # default 0.003; autopilot yaw-rate noise (attitude.csv / ATTITUDE)
  gyro_bias_noise_radps2: 0.0001   # default 1e-4; yaw-rate bias random walk
  gyro_bias_sigma_radps: 0.005     # default 0.005 (~0.3 deg/s); 1-sigma bias of the autopilot's yaw rate at a
                                   # start: its rates are already corrected by the autopilot's own EKF
                                   # (raw MEMS turn-on bias is ~1 deg/s; use 0.0175 for an uncorrected gyro)
  attitude_tilt_sigma_rad: 0.006   # default 0.006; autopilot roll/pitch 1-sigma: the starting guess when
                                   # adaptive_attitude_noise is on
  adaptive_attitude_noise: true    # default true; learn the autopilot's real roll/pitch accuracy from the
                                   # multi fixes' roll (vision resolves roll well, pitch poorly): the
                                   # variance above is scaled by 0.1..25 until the autopilot-vs-vision
                                   # roll differences fit it. Along the line of sight the position rests
                                   # on the pitch (height of the markers above the body origin x pitch
                                   # error), so a guess 1.7x too loose made the aided NEES 0.6-0.8
  attitude_bias_sigma_rad: 0.0      # default 0 (off); 1-sigma constant roll/pitch error of the autopilot
                                   # against the cameras (its board not levelled to them; `vispos check`
                                   # on a recording with attitude.csv measures it, line "level"). > 0
                                   # makes it two filter states learned from the markers. 0.01 for a
                                   # 1-degree misalignment: aided NEES 4.0-8.0 -> 1.04-2.21, < 4 m
                                   # medians 1.3-1.7 -> 0.3-0.8 cm; on a levelled board it costs
                                   # (NEES 1.09-2.35 -> 0.52-2.00), so it is off by default
  attitude_bias_time_s: 300.0      # default 300; correlation time of that error (Gauss-Markov)
  attitude_bias_auto: true         # default true; with attitude_bias_sigma_rad 0, switch the bias
                                   # states on (prior 0.01) once 8+ multi fixes show the cameras'
                                   # roll > 0.5 deg (and 3 standard errors) off the autopilot's: 1 deg
                                   # misaligned, NEES 4.00-8.00 -> 1.28-5.22; never on a level one
  attitude_delay_s: 0.0            # default 0; seconds the autopilot's attitude is late: a sample
                                   # stamped t describes the hull at t - delay. 40 ms late in the
                                   # hard-turn scene: the heading trails by yaw rate x delay,
                                   # filtered NEES 8.3 -> 1.3 with it set
  use_attitude: true               # default true; fuse autopilot roll/pitch and yaw rate when present
  use_compass_yaw: false           # default false; the compass yaw near steel quays can be off by degrees
  compass_sigma_rad: 0.1           # default 0.1; its 1-sigma when use_compass_yaw is true
  # Which fixes the filter fuses when several come from the same corners:
  #   per_marker (default): each marker's stereo fix (mono where there is no stereo), all of one
  #               capture time in one iterated update; the multi fix only initialises.
  #   multi:      the frame's multi-marker pose (needs two or more markers in view). Less honest
  #               at range, where two markers' pitch is loose: the docking's filtered NEES 3.3
  #               (per_marker: 1.3), 4.9 at 7-12 m.
  fuse: per_marker
  fuse_marker_yaw: true            # default true; a stereo fix also measures the body yaw from its marker's
                                   # orientation (the square fitted to the triangulated corners, with the
                                   # fit's variance). Holds the heading with one marker in view and no
                                   # gyro: unaided short occlusion scene, 4-7 m median 4.2 -> 1.3 cm.
                                   # Mono fixes never (IPPE's two-fold ambiguity: heading flips)
  gate_probability: 0.9999         # default 0.9999; chi-square gate: fixes with NIS above its quantile are rejected
  # Per-method gates (default: none, every method uses gate_probability). Keys: stereo, mono
  # (both cameras), multi; values as gate_probability, e.g. a tighter gate on mono fixes, whose
  # range comes from the marker's printed size alone:
  gate_probability_by_method: {mono: 0.999}  # default {mono: 0.999}; per-method gates (mono covers both
                                   # cameras): a mono fix rests on one camera's four corners, the least
                                   # redundant of the fixes (motion blur in a hard turn passed 0.9999)
  fix_noise_scale: 1.0             # default 1.0; multiplies every fix covariance (tuning knob)
  # The map's own uncertainty: each mapped marker centre's 1-sigma per axis (m), added to every
  # per-marker fix's covariance (a survey is not the truth: a total station gives 1-2 mm, a tape
  # a centimetre; a print or mount that is not flat adds to it). At range the markers' centres
  # across the line of sight are known to a millimetre and, through a hull tilted by the
  # waves, tell the heading: 0.001 took the long-range scenes' outputs outside their own 99.9 %
  # ellipse from 16 / 15 to 12 / 7 (aided / unaided) and their 12-20 m NEES from 5.4 / 3.1 to
  # 3.8 / 2.0, and made the short fault scenes (4-7 m, an exact simulated map) underconfident
  # (NEES 0.6-0.98). Added per frame: it bounds one frame's say, it does not stop the filter
  # averaging a constant map error over many frames.
  map_sigma_m: 0.0                 # default 0 (m; 0 = the map exact); at sea: your survey's precision
  init_max_pos_sigma_m: 0.5        # default 0.5; only initialise from a fix whose position sigma is below this
  init_wait_for_multi_s: 2.0       # default 2.0; with no multi-marker fix to start from, a single marker's
                                   # stereo fix starts the track at once, a mono fix only after this long
  lockout_frames: 3                # default 3; this many frames of mutually consistent multi-marker fixes,
                                   # all rejected by the gate, re-initialise the filter (reset_counter + 1)
  unsynchronised_prefer: left      # default left; left | right | none. A pair stamped as simultaneous whose
                                   # images are not (vispos check's `sync` line) that the prediction cannot
                                   # decide: fuse this camera's fixes, widened by the other camera's
                                   # disagreement (honest either way); none: fuse neither
  history_s: 1.0                   # default 1.0; late inputs up to this much older than the newest are fused
                                   # in time order (rewind and replay); older ones get a too_late record
  # Adaptive process noise (covariance matching): when the fused fixes' NIS per degree of freedom
  # stays above 1 (the motion model is smoother than the sea: waves turning the hull), all process
  # noises are scaled up until it does not; never below the values above.
  adaptive_noise: true             # default true
  adaptive_gyro_yaw_noise: true    # default true; aided: the yaw-acceleration noise follows the autopilot's
                                   # measured yaw-rate changes (false: always yaw_accel_noise_aided_radps2)
  adaptive_yaw_accel: true         # default true; unaided: raise yaw_accel_noise_radps2 (up to the aided
                                   # value) to what the multi fixes' yaw second differences show; those
                                   # over every other of five fixes (the fixes' own noise 16x smaller,
                                   # the sea's at most 2x) tell how far the fixes under-claim their yaw,
                                   # so that excess is not read as a rough sea (docs/faults.md)
  adaptive_noise_max: 30.0         # default 30; largest scale of the process noise
  coast_after_s: 0.5               # default 0.5; no accepted fix for this long -> status "coasting";
                                   # after twice this long the track restarts (reset_counter + 1): from
                                   # the first multi fix that passes the start-up checks when no fix at
                                   # all came meanwhile (a stall), else from the first fused fixes
  lost_after_s: 3.0                # default 3.0; no accepted fix for this long -> "lost": output stops
  # The frame's named decision steps (filters/steps.py), each handling one fault; all on is the
  # product. Switch one off only to measure what it does (bench/ablation.py prints the table).
  steps:
    unsynchronised: true           # default true; an unsynchronised pair: keep the camera the
                                   # prediction believes (off: gate both cameras' fixes as usual)
    stale_restart: true            # default true; after a stale coast, restart from a multi fix that
                                   # passes the start-up checks instead of gating against the stale state
    manoeuvre: true                # default true; a multi fix that fits only a wider motion noise
                                   # (a hard turn's onset) widens the prior for its capture time
    joint_consistency: true        # default true; fixes that pass one by one but disagree together:
                                   # the worst is kept out (a phantom copy under a wide prior)
    lone_monos: true               # default true; a lone mono fix off the state the other fixes give
                                   # is kept out
    reacquire: true                # default true; the first fixes after a stale coast restart the track
                                   # (confirmation again, reset_counter + 1) unless they continue it
    lockout: true                  # default true; lockout_frames of consistent fixes all rejected:
                                   # re-initialise from them (and withhold "ok" meanwhile)
    start_checks: true             # default true; a multi fix starts a track only with a plausible
                                   # height and tilt and agreeing with the frame's stereo fixes
    arc_covariance: true           # default true; report the position's second-order heading term
                                   # (the arc a heading error swings the position along)
    start_confirmation: true       # default true; a new track is "init" (not sent) until the frames after its
                                   #   start confirm its heading, each from its own fixes alone: refuted (a
                                   #   chi-square at confirm_probability) it restarts from that frame where one
                                   #   of its fixes may start a track (init_max_pos_sigma_m), else it ends;
                                   #   confirmed once they rule
                                   #   out a heading confirm_offset_m off at their range, or after confirm_frames
    heading_budget: true           # default true; the heading variance never below what the fused frames' own
                                   #   headings (each from its fixes alone) support, their variances scaled by
                                   #   how much consecutive frames scatter beyond their claims (a factor >= 1
                                   #   that also scales every fix's noise): at 11-16 m the joint update took
                                   #   heading from the markers' heights through roll and pitch, 3-10 deg off
                                   #   at a claimed 1-2 (docs/faults.md "The heading budget"); no one frame is
                                   #   believed alone: the sharpest must agree with the others (99 %), else the
                                   #   heading is what the others support ("No frame believed alone"), and the
                                   #   track's heading variance is at least budget + (its heading less theirs)^2
    view_repeats: true             # default true; a marker seen again from the same view (its corners within
                                   #   a quarter pixel of its last fused fix: the same pixel-grid errors) counts
                                   #   less each time (the k-th repeat's noise x (1 + k)): a boat parked 12 m
                                   #   out in calm water averaged one view for 8 s into NEES 50-290
  # Decision limits and adaptation rates inside the filter (filters/ekf.py), tuned on the
  # fault scenes; change them only with bench/faults.py and bench/nees_seeds.py at hand.
  advanced:
    lockout_agree_m: 0.5           # default 0.5; lock-out: consecutive rejected multi fixes agree
    lockout_max_speed_mps: 3.0     # default 3.0;   within lockout_agree_m + this x their time apart
    init_min_fixes: 2              # default 2; fused capture times after a (re)start before status "ok"
    start_prior: flat              # default flat; flat | fix. A track started at the top of a frame has
                                   #   that frame's fixes fused into it at once. flat: the start fix is only
                                   #   where the update is linearised (north, east and heading free; height
                                   #   and tilt from the hull prior or the autopilot; a mono start keeps its
                                   #   heading), so the frame's fixes give the covariance, once. fix: the start
                                   #   fix's own covariance (times start_prior_scale), linearised at its pose:
                                   #   at range a heading many degrees off claimed with confidence.
                                   #   A multi fix over a marker without a stereo fix in the frame keeps
                                   #   "fix" (it knows more than the frame fuses). docs/faults.md "Long range"
    start_prior_scale: 1.0         # default 1; with start_prior fix (or a multi start the frame does not
                                   #   cover): >1 widens the start fix's covariance first
    confirm_frames: 3              # default 3; fused frames after a start that must confirm its heading
    confirm_probability: 0.99      # default 0.99; the confirmation's chi-square quantile (1 % false alarms)
                                   #   and its early test's bounds (1 % either way)
    confirm_offset_m: 0.5          # default 0.5 (m); confirmed early once the frames rule out a heading
                                   #   error that would put the position this far off across the line of sight
    arc_coverage: 0.999            # default 0.999; with steps.arc_covariance, the reported ellipse at this
                                   #   probability holds the arc a heading error swings the position along, for
                                   #   a heading error up to that two-sided quantile of its sigma (radial variance
                                   #   9.8 r^2 yaw_var^2 at 0.999; 3/4, the arc's own variance, at most 0.9)
    resume_probability: 0.99       # default 0.99; after a stale coast the fixes continue the track
    resume_max_jump_m: 1.0         # default 1.0;   (no restart) inside this region of the prediction
                                   #   and within this distance of it
    unsync_decide_d2: 9.0          # default 9.0; an unsynchronised pair: one camera's fixes must fit
                                   #   the prediction this much better (chi-square) to be taken
    multi_decide_d2: 9.0           # default 9.0; the autopilot attitude decides an ambiguous multi
                                   #   fix when it favours one pose by this much (chi-square)
    adapt_alpha: 0.1               # default 0.1; weight of the newest frame in the running NIS
                                   #   that adaptive_noise follows
    manoeuvre_q_scale: 9.0         # default 9.0; a multi fix that fails its gate but fits the motion
                                   #   noise raised this many times (variance) marks a manoeuvre;
                                   #   that wider prior is used (1 = off)
    attitude_fresh_s: 0.5          # default 0.5; an autopilot sample younger than this counts as aiding
    att_adapt_gain: 0.03           # default 0.03; adaptive tilt noise: tracking gain of the roll-NIS
    att_adapt_step_max: 1.25       # default 1.25;  stochastic approximation, largest factor per step,
    att_scale_min: 0.1             # default 0.1;   and the range of the variance scale
    att_scale_max: 25.0            # default 25.0
    auto_bias_min_deg: 0.5         # default 0.5; attitude_bias_auto: the cameras' roll off the
    auto_bias_min_fixes: 8         # default 8;     autopilot's by more than this (and 3 standard
    auto_bias_sigma_rad: 0.01      # default 0.01;  errors) over this many multi fixes switches the
                                   #   tilt-bias states on with this prior (the check "level" line)
    heave_adapt_gain: 0.01         # default 0.01; adaptive_heave: tracking gain of the heave variance,
    heave_scale_min: 0.25          # default 0.25;  the learned sigma within [min, max] x heave_sigma_m,
    heave_scale_max: 3.0           # default 3.0
    heave_observed: 0.5            # default 0.5;   learned only while P_down < this x the prior variance
    joint_prior_inflation: 100.0   # default 100; the joint check of a frame's fixes: the prior widened
    joint_margin: 10.0             # default 10;    this much (variance), a fix kept out when the joint
                                   #   NIS exceeds this many times its quantile (gross disagreement)
    yaw_learn_gain: 0.1            # default 0.1; unaided yaw-acceleration noise learned from the multi
    yaw_learn_max_dt_s: 0.75       # default 0.75;  fixes' yaw: gain, and largest spacing of three yaws

outputs:
  mavlink:
    enabled: true                  # default true
    url: udp:127.0.0.1:14550       # default udp:127.0.0.1:14550; any transport URL (see nmea.url),
                                   # also udpin:HOST:PORT = listen, answer whoever sent last (MAVProxy
                                   # style; 127.0.0.1 unless other machines must reach it)
    system_id: 1                   # default 1; MAVLink system id of the vehicle
    component_id: 197              # default 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    target_system: 1               # default 1; the autopilot's system id (origin, and whose
                                   # HEARTBEAT/ATTITUDE/GPS_GLOBAL_ORIGIN are read)
    profile: ardupilot             # default ardupilot (VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE);
                                   # px4 = ODOMETRY (LOCAL_FRD/BODY_FRD, w-x-y-z quaternion)
    rate_hz: null                  # default null = the profile's: ardupilot 20, px4 30; at most this
                                   # many estimates per second of capture time (ArduPilot needs >= 4,
                                   # PX4 is tuned for ~30; the camera's frame rate is the ceiling);
                                   # an estimate with a new reset_counter is never held back
    timesync: true                 # default true; TIMESYNC every second (SYSTEM_TIME as fallback) to
                                   # send usec on the autopilot's clock; false = capture clock
    signing_key_file: null         # default null (unsigned); MAVLink 2 signing key file, 64 hex digits
                                   # (make one: vispos mavlink-key --out FILE); signs every packet
    accept_unsigned: true          # default true; with signing on, false refuses unsigned packets
                                   # from the link (badly signed ones are always refused)
    signing_link_id: 0             # default 0; link id in our signatures (0..255)
    signing_timestamp_file: null   # default null; with signing on, where the highest signing timestamp
                                   # is kept across restarts (written every 10 s, e.g.
                                   # /var/lib/vispos/signing.timestamp): a packet recorded before a restart
                                   # and replayed after it is refused even where the clock is wrong
    statustext_interval_s: 5.0     # default 5; STATUSTEXT to the operator: state changes only (status,
                                   # reset, clock sync, delay advice), at most one per this many seconds
                                   # per kind; a change held back goes out when the interval is over
    delay_advice_samples: 300      # default 300 (1..2000); sends measured before the delay to set
                                   # (VISO_DELAY_MS / EKF2_EV_DELAY, from 3 blocks of 100) is settled: told
                                   # once as STATUSTEXT and in the daemon's event log (always in
                                   # `vispos status`, marked "still measuring" before)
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
  mcap:                            # what --mcap FILE (vispos run, vispos replay) writes for Foxglove /
                                   # Lichtblick (docs/foxglove.md); the file: --mcap FILE, or daemon.mcap
    images:
      enabled: true                # default true; camera images (JPEG) with marker overlays
      every_n_frames: 5            # default 5 (1..100000); every n-th processed frame, the first included
      max_side_px: 640             # default 640 (32..16384); longer side cap, larger images shrunk
                                   # (overlays scaled alike); 16384 = full size
      jpeg_quality: 75             # default 75 (1..100)
    compression: zstd              # default zstd; chunk compression: zstd | lz4 | none
  ros2_bag:                        # what --ros2-bag DIR writes: a rosbag2 (MCAP storage) without ROS
    images:                        # the bag's sensor_msgs/CompressedImage; same keys and defaults as mcap.images
      enabled: true
      every_n_frames: 5
      max_side_px: 640
      jpeg_quality: 75
    map_frame: map                 # default map; frame id of the poses (ENU, REP-103/105)
    base_frame: base_link          # default base_link; the vessel's frame id (FLU)
  live_view:                       # vispos run --live-view: the MCAP's channels served live to Foxglove /
                                   # Lichtblick over WebSocket (docs/foxglove.md); `vispos replay` ignores it.
                                   # The daemon serves it too when enabled (or vispos daemon --live-view)
    enabled: false                 # default false; --live-view or --live-port N turn it on
    host: 127.0.0.1                # default 127.0.0.1 (this machine only); an IP address or host name.
                                   # 0.0.0.0 serves every network the vessel is on, with no password:
                                   # anyone who reaches the port sees the cameras and the position
    port: 8765                     # default 8765 (Foxglove's); 0 .. 65535, 0: any free port (printed);
                                   # --live-port N. A port in use stops the run before its first frame
    images:                        # same keys and defaults as mcap.images
      enabled: true
      every_n_frames: 5
      max_side_px: 640
      jpeg_quality: 75
    max_image_rate_hz: 5.0         # default 5.0 (> 0, <= 1000); images at most this often (wall clock),
                                   # JPEG-encoded off the vision thread; one that finds the encoder busy
                                   # replaces the waiting one (counted as dropped in the run's summary)
    backlog_messages: 256          # default 256 (16 .. 100000); messages queued per viewer: a viewer
                                   # that does not read loses its oldest, the run never waits for it
    wait_for_viewer_s: 0.0         # default 0 (0 .. 3600 s); hold the first frame until a viewer has
                                   # subscribed, at most this long (watch a recording from its start);
                                   # vispos run only: the daemon does not hold its cameras (ignored, said)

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
                                   #   recording: location = a recording directory (docs/formats.md) (frames.csv; this
                                   #              camera plays its column), at its own timestamps
                                   #   genicam:   GenICam/GigE camera (pip install 'vispos[genicam]');
                                   #              location = serial number or "first"; capture times
                                   #              from the camera's clock (vispos/io/genicam.py)
      location: 0                  # prefer a stable path such as /dev/v4l/by-id/usb-...-video-index0
                                   # (indices can change between boots)
      loop: false                  # default false; file/recording: play again at the end (else the
                                   # camera ends; when every camera has ended the daemon exits 0)
      loop_mode: bounce            # default bounce; recording with loop: bounce plays it backward, then
                                   # forward again (the vessel's path stays continuous: no jump the filter
                                   # must reject, no hole in what the autopilot gets); restart plays it
                                   # from the start (a jump: the filter re-initialises, reset_counter + 1).
                                   # A video file always restarts (vispos/io/playback.py)
      fps: null                    # default null; device: frame rate to request; file: override the file's
      fourcc: null                 # default null; device: pixel format to request, e.g. GREY, Y800, MJPG
      timestamps: driver           # default driver: capture time from the driver (V4L2 buffer time,
                                   # stream timestamps), falling back to arrival when unusable (counted);
                                   # arrival: the time the frame reached us. Files/recordings: their schedule
      queue_frames: 4              # default 4; frames waiting for pairing; when full the oldest is dropped
      cti: null                    # default null; genicam: GenTL producer .cti file (null: $GENICAM_GENTL64_PATH)
      trigger: free                # default free; genicam: free (free-running at fps) | hardware (exposure
                                   # starts on a pulse: both cameras of a triggered pair share the instant)
      trigger_line: Line0          # default Line0; genicam with trigger hardware: the input line
    right:                         # omit for a mono rig; same keys as left
      kind: device
      location: 1
  vision_threads: 1                # default 1; frames detected in parallel. On 2 idle cores
                                   # (bench/throughput.py) 1 thread sustains 12 fps stereo at ~45 ms
                                   # capture -> message, 2 threads 15 fps at ~90 ms: raise it for faster
                                   # cameras or more cores
  camera_processes: auto           # default auto; auto | on | off. The right camera's detection in a
                                   # process of its own while the vision thread detects the left one
                                   # (a frame waits for the slower camera, not both). auto: on for a
                                   # stereo rig where the daemon may use 2+ cores. A child that fails
                                   # hands its images back to the vision thread (no frame lost).
                                   # Each child: ~100 MB of memory (RSS)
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
  record:                          # optional frame recording in the recording layout of docs/formats.md (replay with vispos run)
    enabled: false                 # default false
    dir: /var/lib/vispos/recordings  # default /var/lib/vispos/recordings; one <UTC start>/ directory per run
    every_n_frames: 1              # default 1; record every n-th frame
    min_free_mb: 1024.0            # default 1024; below this much free disk recording stops (the daemon goes on)
    queue_frames: 8                # default 8; frames waiting to be written; when full the oldest is dropped
  mcap:                            # MCAP for Foxglove / Lichtblick beside the logs: <logs.dir>/vispos.mcap while
                                   # written, finished (summary + index) and renamed vispos.<UTC start>.mcap
                                   # (e.g. vispos.20261224T061612.345Z.mcap) on rotation and at shutdown
                                   # (SIGTERM too); a vispos.mcap found at start was left by a crash: set aside
                                   # as vispos.<UTC time>-unfinished.mcap (mcap recover repairs it). What goes
                                   # in (channels, images, compression): outputs.mcap; docs/foxglove.md
    enabled: false                 # default false
    max_file_mb: 256.0             # default 256 (> 0); rotate at this size on disk (checked per frame;
                                   # the writer flushes in ~1 MB chunks, so up to one chunk later) ...
    max_file_age_s: 3600.0         # default 3600 (> 0, <= 30 days); ... or this age (wall clock)
    keep_files: 16                 # default 16 (>= 1); finished files kept (oldest deleted): the disk holds at
                                   # most about (keep_files + 1) x max_file_mb
  ros2_bag:                        # a rosbag2 (MCAP storage) beside the logs: <logs.dir>/ros2_bag/ while written,
                                   # ros2_bag.<UTC start>/ when finished (metadata.yaml written); what goes in:
                                   # outputs.ros2_bag. Same keys and defaults as mcap
    enabled: false
    max_file_mb: 256.0
    max_file_age_s: 3600.0
    keep_files: 16
  viewer_queue_frames: 8           # default 8 (1 .. 256); the MCAP writer, the bag writer and the live view
                                   # (outputs.live_view.enabled, or --live-view) each run on a thread of their
                                   # own, fed through a queue of this many frames: when full the oldest is
                                   # dropped and counted (status.json viewers, vispos status), so vision never
                                   # waits for a slow disk or viewer. Only every images.every_n_frames-th
                                   # frame holds its images in the queue

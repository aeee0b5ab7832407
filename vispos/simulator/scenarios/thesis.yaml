# vispos simulator scenario: the thesis experiment (2020 NTNU thesis, chapter 8) on the seed rig.
# The vessel starts with the left camera ~12 m from the two markers, approaches the quay wall at
# ~0.7 m/s to ~2 m, pauses, and reverses back out to ~12 m, bow towards the wall throughout, with
# waves turning the hull by about +-2 deg. Every key is shown with its default where it has one.
# Units are in the key names; frames: dock = local NED (the quay wall is the plane north = 0,
# facing south; the water surface is down = 0), body = FRD.

# extends: NAME|FILE            # optional: this scenario is that one (built-in name or path relative
                                 # to this file) with the keys below laid over it (mappings merged key
                                 # by key, lists replaced); e.g. `extends: fault_phantom` + `config: rig2`
                                 # runs the phantom scene on the second rig
config: thesis                   # built-in config name, or a config path relative to this file
seed: 2020                       # default 0; every random draw (wave phases, textures, noise) derives from it
fps: 5.0                         # default 5; frame rate of the stereo pairs
t0_s: 1000.0                     # default 1000; capture-clock time of frame 0
duration_s: 35.0                 # required; frames at t0_s + i / fps while i / fps < duration_s

trajectory:
  # Body-origin waypoints; t_s is seconds after t0_s. Interpolated per axis by a monotone cubic
  # (no overshoot, continuous speed); a repeated position is a pause; before the first and after
  # the last waypoint the vessel holds still. yaw_deg: heading clockwise from north, unwrapped.
  waypoints:
    - {t_s: 0.0,  north_m: -12.2, east_m: 0.10, yaw_deg: 0.0}
    - {t_s: 1.0,  north_m: -11.9, east_m: 0.10, yaw_deg: 0.0}
    - {t_s: 8.0,  north_m: -7.0,  east_m: 0.20, yaw_deg: 1.0}
    - {t_s: 14.5, north_m: -2.5,  east_m: 0.15, yaw_deg: 0.5}
    - {t_s: 15.5, north_m: -2.2,  east_m: 0.15, yaw_deg: 0.5}
    - {t_s: 18.0, north_m: -2.2,  east_m: 0.15, yaw_deg: 0.5}
    - {t_s: 19.0, north_m: -2.5,  east_m: 0.15, yaw_deg: 0.5}
    - {t_s: 26.0, north_m: -7.4,  east_m: 0.00, yaw_deg: -1.0}
    - {t_s: 32.5, north_m: -11.9, east_m: 0.05, yaw_deg: 0.0}
    - {t_s: 33.5, north_m: -12.2, east_m: 0.05, yaw_deg: 0.0}
  # A waypoint may add `teleport: true` (default false): the vessel jumps there at its t_s (it
  # holds still at the previous waypoint until then): a re-localisation after a stall.
  down_m: 0.0                    # default 0; mean down of the body origin (0 = water line)
  heading_of: body               # default body; what yaw_deg is the heading of: body (x axis) or
                                 # left_camera (the left camera's levelled optical axis: the same
                                 # scene then aims the cameras alike on any rig)

waves:
  # Sums of sinusoids amplitude * sin(2 pi t / period_s + phase), phases drawn from the seed.
  # Defaults: none (a flat calm).
  roll_deg:  [{amplitude: 1.4, period_s: 4.3}, {amplitude: 0.6, period_s: 5.7}]
  pitch_deg: [{amplitude: 1.2, period_s: 3.6}, {amplitude: 0.7, period_s: 5.1}]
  yaw_deg:   [{amplitude: 1.3, period_s: 5.3}, {amplitude: 0.6, period_s: 3.3}]
  heave_m:   [{amplitude: 0.025, period_s: 3.9}, {amplitude: 0.01, period_s: 5.9}]

scene:
  wall_height_m: 2.5             # default 2.5; the wall top is at down = -wall_height_m
  wall_east_m: [-30.0, 30.0]     # default [-30, 30]; extent of the wall (beyond it: sky)
  texel_m: 0.004                 # default 0.004; finest concrete-texture resolution (mip levels below it)
  quiet_zone_cells: 1.0          # default 1.0 (>= 1); white paper margin around each marker, in marker cells
  marker_supersample: 4          # default 4; n x n sub-pixel rays per pixel on the markers (N-rooks pattern)
  background_scale: 1.0          # default 1; wall, sky and water rendered at this fraction of the
                                 # resolution and upsampled (markers stay exact); 0.5 ~3x faster

photometric:
  # Linear sensor: DN = gain(t) * camera gain * vignetting * albedo * white_dn, blurred, plus noise.
  white_dn: 215.0                # default 215; DN of an albedo-1 surface at gain 1
  gain_variation:                # default none; relative global gain changes over time (0.1 = +-10 %)
    - {amplitude: 0.08, period_s: 13.0}
    - {amplitude: 0.03, period_s: 4.7}
  right_gain: 0.96               # default 0.96; right camera exposure relative to the left
  noise_sigma_dn: 2.0            # default 2.0; Gaussian read noise, 1 sigma (DN)
  shot_noise_dn: 0.025           # default 0; shot-noise variance (DN^2) per DN of signal: 1 / (electrons
                                 # per DN); 0.025 ~ a 10 ke- sensor at 8 bit, ~3 DN on white
  vignetting: 0.25               # default 0.25; relative fall-off at the image corners
  blur_sigma_px: 0.5             # default 0.5; Gaussian optical blur (px)
  sky_albedo: 1.05               # default 1.05
  wall_albedo: 0.42              # default 0.42; mean of the concrete texture
  water_albedo: 0.10             # default 0.10
  paper_albedo: 0.85             # default 0.85; marker white and quiet zone
  ink_albedo: 0.05               # default 0.05; marker black
  exposure_s: 0.0                # default 0; motion blur: each image averages the scene over this
                                 # exposure centred on its capture time (0 = instantaneous)
  exposure_samples: 5            # default 5; instants sampled across the exposure
  gamma: 1.0                     # default 1 (linear); the 8-bit encoding after the noise,
                                 # DN = 255 (linear / 255)^(1 / gamma): 2.2 ~ sRGB, as other renderers write

reflections:
  enabled: true                  # default true; mirror images of wall, sky and markers in the water
  reflectance: 0.35              # default 0.35; fraction of the mirrored radiance
  ripple_rad: 0.006              # default 0.006; rms slope of the water surface (distorts the mirror image)
  ripple_scale_m: 0.4            # default 0.4; ripple wavelength
  ripple_speed_mps: 0.3          # default 0.3; drift of the ripple pattern

stereo:
  right_time_offset_s: 0.0       # default 0; capture time of the right image minus the left (stereo skew)

attitude:
  # The autopilot's ATTITUDE stream written as attitude.csv (docs/formats.md), with its own errors.
  enabled: true                  # default true
  rate_hz: 20.0                  # default 20
  tilt_noise_deg: 0.2            # default 0.2; roll/pitch white noise, 1 sigma
  tilt_bias_deg: [0.0, 0.0]      # default [0, 0]; constant roll, pitch error (board not levelled
                                 # to the cameras; filter.attitude_bias_sigma_rad learns it)
  rate_noise_degps: 0.05         # default 0.05; gyro white noise, 1 sigma
  gyro_bias_degps: [0.03, -0.02, 0.05]   # default [0.03, -0.02, 0.05]; constant p, q, r bias
  compass_offset_deg: 3.0        # default 3.0; constant compass yaw error (steel quay)
  compass_noise_deg: 0.3         # default 0.3

faults:
  # Faults injected into the scene and the frame stream (issue 3; the fault_* scenarios use them).
  # Time windows [t_s, until_s) are seconds after t0_s; until_s defaults to "for ever".
  extra_markers: []              # default none; printed markers that are not the surveyed ones:
    # - {id: 1, center_ned_m: [0.0, 2.6, -1.0]}  # a phantom: a second copy of mapped id 1
    # - {id: 7, size_m: 0.26, center_ned_m: [0.0, 1.4, -1.0]}  # a decoy: an unmapped id
    # - {id: 2, size_scale: 0.7, center_ned_m: [0.0, -1.6, -0.9], facing_deg: 180.0}
    #   keys: id (in the rig's dictionary), center_ned_m, facing_deg (default 180), size_m (default:
    #   the mapped size of that id; required for an unmapped id), size_scale (default 1)
  occluders: []                  # default none; flat panels in front of the wall (north < 0):
    # - {center_ned_m: [-0.15, 0.4, -1.0], width_m: 0.45, height_m: 0.5, albedo: 0.15,
    #    t_s: 3.0, until_s: 6.5}    (albedo default 0.2)
  glare: []                      # default none; additive veiling glare, saturating at 255:
    # - {camera: both, u_frac: 0.5, v_frac: 0.5, radius_frac: 0.15, peak_dn: 150,
    #    drift_frac_per_s: [0.0, 0.0], t_s: 0.0, until_s: 5.0}
    #   (these are the defaults; position and 1-sigma radius as fractions of the image width/height)
  timing: []                     # default none; capture/delivery faults of the frames whose nominal
    # capture time lies in the window (every `every`-th, default 1):
    # - {kind: drop, t_s: 2.4, until_s: 5.4}             # frames never arrive (a stall)
    # - {kind: drop_right, t_s: 6.0, until_s: 7.0}       # right image missing
    # - {kind: skew, t_s: 0, until_s: 14, every: 3, offset_s: 0.06}  # right captured 60 ms late;
    #                                                    # frames.csv has the true capture times
    # - {kind: skew_unstamped, t_s: 0, until_s: 14, every: 3, offset_s: 0.06}  # the same, but
    #                                                    # stamped as the left (only the images show it)
    # - {kind: duplicate, t_s: 1.0, until_s: 2.0}        # delivered twice
    # - {kind: swap, t_s: 3.0, until_s: 3.2}             # delivered after the next frame
    # - {kind: stamp_jump, t_s: 4.0, until_s: 4.2, offset_s: 0.5}  # timestamps off (clock glitch)

# Closed-loop docking from 25 m: as dock_15m (every key documented there), starting farther
# out. At 25 m a 0.26 m marker is ~8 px on the thesis rig: the filter may stay in `init` or
# refuse until the boat is nearer; the approach leg's timeout lets the run report that.
scenario: thesis
fps: 7.0
start: {north_m: -25.0, east_m: 0.0, yaw_deg: 0.0}
markers:                         # the berth of dock_15m (documented there)
  - {id: 1, size_m: 0.2628, center_ned_m: [0.0, -0.4, -1.0], facing_deg: 180.0}
  - {id: 2, size_m: 0.2628, center_ned_m: [0.0, 0.4, -1.0], facing_deg: 180.0}
  - {id: 3, size_m: 0.8, center_ned_m: [0.0, -5.0, -1.2], facing_deg: 180.0}
  - {id: 4, size_m: 0.8, center_ned_m: [0.0, 5.0, -1.2], facing_deg: 180.0}
legs:
  - {name: approach, phase: approach, north_m: -2.0, east_m: 0.0, speed_mps: 0.5,
     arrive_radius_m: 0.15, timeout_s: 120.0}
  - {name: berth, phase: hold, north_m: -2.0, east_m: 0.0, speed_mps: 0.2,
     arrive_radius_m: 0.10, hold_s: 30.0, settle_s: 2.0, timeout_s: 60.0}
  - {name: leave, phase: leave, north_m: -8.0, east_m: 0.0, speed_mps: 0.5, reverse: true,
     arrive_radius_m: 0.5, timeout_s: 40.0}

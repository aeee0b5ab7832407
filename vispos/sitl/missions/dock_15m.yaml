# Closed-loop docking from 15 m (vispos sitl run dock_15m; docs/closed_loop.md).
# Every key with its default; positions: body origin in the dock frame (NED m from the
# config's datum, which is also the autopilot's EKF origin); headings deg clockwise from north.
scenario: thesis                 # default thesis; the scene (rig, quay, markers, waves, lighting):
                                 # a built-in scenario or a path relative to this file; its
                                 # trajectory is not used, the autopilot moves the boat
waves: true                      # default true; false: calm water (--calm)
use_autopilot_attitude: true     # default true; fuse the autopilot's ATTITUDE (plus the waves,
                                 # which SITL's physics lacks); false: vision only (--no-attitude)
fps: 7.0                         # default 5; camera frames per second of autopilot time: at 5 one
                                 # frame without a fused fix is a 0.4 s gap between estimates, over
                                 # ArduPilot's 0.3 s vision health limit (docs/closed_loop.md); at 7, 0.29 s
start:                           # where the boat starts (SITL: vispos sitl home dock_15m -> --home)
  north_m: -15.0
  east_m: 0.0                    # default 0
  yaw_deg: 0.0                   # default 0 (facing the quay)
legs:                            # GUIDED targets, one after another
  - name: approach
    phase: approach              # approach | hold | leave: what is scored (results.py)
    north_m: -2.0                # 2 m off the quay: the berth
    east_m: 0.0
    speed_mps: 0.5               # default 0.5; MAV_CMD_DO_CHANGE_SPEED
    arrive_radius_m: 0.15        # default 0.15; reached when the autopilot's position is this close
    hold_s: 0.0                  # default 0
    timeout_s: 90.0              # default 120; move on after this long (reported)
  - name: berth
    phase: hold
    north_m: -2.0
    east_m: 0.0
    speed_mps: 0.2
    arrive_radius_m: 0.10
    hold_s: 30.0                 # hold 30 s at the berth
    settle_s: 2.0                # default 0; the berth error is scored from this long after the hold
                                 # opens (before: berth_entry_m): the hold opens at arrive_radius_m, the
                                 # boat still closing; from 0.2 m/s at WP_ACCEL 0.15 m/s^2 it stops in 1.3 s
    timeout_s: 60.0
  - name: leave
    phase: leave
    north_m: -8.0
    east_m: 0.0
    speed_mps: 0.5
    reverse: true                # default false; back out (MAV_CMD_DO_SET_REVERSE): the cameras stay on the quay
    arrive_radius_m: 0.5
    timeout_s: 40.0
markers:                         # default null (the scenario's rig config's map); the berth's surveyed
                                 # markers, rendered and used by the pipeline alike (config `markers` keys).
                                 # The thesis pair (0.26 m, 0.8 m apart) at the berth, and two 0.8 m
                                 # approach boards 10 m apart (the berth's ends) on the same wall for
                                 # 6-25 m, where the pair alone is 8-17 px and its 0.8 m span gives the
                                 # heading to a few degrees (docs/closed_loop.md "The berth"); the
                                 # boards leave the view nearer than ~6 m, the pair stays in it to the berth
  - {id: 1, size_m: 0.2628, center_ned_m: [0.0, -0.4, -1.0], facing_deg: 180.0}
  - {id: 2, size_m: 0.2628, center_ned_m: [0.0, 0.4, -1.0], facing_deg: 180.0}
  - {id: 3, size_m: 0.8, center_ned_m: [0.0, -5.0, -1.2], facing_deg: 180.0}
  - {id: 4, size_m: 0.8, center_ned_m: [0.0, 5.0, -1.2], facing_deg: 180.0}
render:                          # the loop's render cost; null keeps the scenario's scene keys
  marker_supersample: null       # default null (thesis: 4); 2 is ~15 % cheaper per pair
  background_scale: null         # default null (thesis: 1.0); 0.5 is ~15 % cheaper per pair
link:
  truth: simstate                # default simstate | sim_state | local_position (not truth: see mission.py)
  stream_rate_hz: 25.0           # default 25; SIMSTATE, ATTITUDE, LOCAL_POSITION_NED, SYSTEM_TIME rate
  target_period_s: 1.0           # default 1; the current GUIDED target is resent this often
  gcs_system_id: 255             # default 255; the harness's mission commands come from this system
  start_timeout_s: 30.0          # default 30; wall seconds to hear the autopilot's truth
  arm: true                      # default true; ask GUIDED + arm once our status is ok for 2 s
  guided_mode: 15                # default 15 (ArduPilot Rover GUIDED)
tail_s: 2.0                      # default 2; the run goes on this long after the last leg
refuse:                          # when the harness stops rather than drive on a track it does not believe
  wait_ok_s: 60.0                # default 60; autopilot s from the first frame for our status to be ok
                                 # for 2 s (then GUIDED + arm); else the run ends "refused", never armed
  silent_s: 1.0                  # default 1; under way, no estimate sent this long (not ok, or every
                                 # fix refused): the autopilot is put in HOLD, the run ends "refused";
                                 # null: drive on
  hold_mode: 4                   # default 4 (ArduPilot Rover HOLD)

# Short variant of fault_teleport for the tests: its first 7 s (stall 2.5-4.5 s, jump at 3 s),
# background at half resolution.
extends: fault_teleport
duration_s: 7.0
scene: {background_scale: 0.5, wall_east_m: [-12.0, 12.0]}

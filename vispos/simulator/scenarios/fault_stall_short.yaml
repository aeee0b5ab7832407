# Short variant of fault_stall for the tests: its first 8 s (the stall is 2.4-5.4 s),
# background at half resolution.
extends: fault_stall
duration_s: 8.0
scene: {background_scale: 0.5, wall_east_m: [-12.0, 12.0]}

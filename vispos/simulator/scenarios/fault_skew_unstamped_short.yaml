# Short variant of fault_skew_unstamped for the tests: its first 5 s, background at half resolution.
extends: fault_skew_unstamped
duration_s: 5.0
scene: {background_scale: 0.5, wall_east_m: [-12.0, 12.0]}

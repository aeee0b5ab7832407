# Short variant of fault_reflections for the tests: its first 5 s, background at full resolution
# (the mirror images come from the background renderer).
extends: fault_reflections
duration_s: 5.0
scene: {wall_east_m: [-12.0, 12.0]}

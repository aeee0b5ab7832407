# Fault scene (issue 3): stereo skew the stamps do not show. fault_skew's pairs (every third
# right image captured 60 ms after its left, from 8 to 10 s every second one 200 ms early),
# but every right image stamped with its left's time (a driver that stamps the pair once):
# only the images tell. A skewed pair triangulates several cm off with a cm-sized covariance;
# its cameras disagree on every marker (the "pair" check), and the filter takes at most one
# camera's fixes.
extends: fault_skew
seed: 34
faults:
  timing:
    - {kind: skew_unstamped, t_s: 0.0, until_s: 14.0, every: 3, offset_s: 0.06}
    - {kind: skew_unstamped, t_s: 8.0, until_s: 10.0, every: 2, offset_s: -0.2}

#!/usr/bin/env bash
# One closed-loop run against ArduPilot Rover SITL (docs/closed_loop.md), both in a private
# network namespace (root; SITL binds 0.0.0.0 and waits for a client on TCP 5760).
#   tools/sitl_closed_loop.sh MISSION OUT_DIR [vispos sitl run flags: --calm --no-attitude ...]
# SPEEDUP: SITL's --speedup (default 1); below 1 when the renderer cannot keep the mission's
#   fps in real time (frames the loop is too slow for are skipped: gaps the summary counts).
# HOME_NORTH_M: start SITL there instead of the mission start (north m from the datum).
# ARDUPILOT: the ArduPilot tree (default /tmp/ardupilot) with build/sitl/bin/ardurover.
# PYTHON: the interpreter whose vispos runs (default python; `-m vispos.cli`, so a work tree's
#   vispos is used when run from its root, not an installed console script's).
set -euo pipefail
M=$1; OUT=$2; shift 2
AP=${ARDUPILOT:-/tmp/ardupilot}
PY=${PYTHON:-python}
SPEEDUP=${SPEEDUP:-1}
P=$AP/Tools/autotest/default_params
V=$($PY -c 'import vispos.sitl.missions as m, os; print(os.path.dirname(m.__file__))')/sitl_vision.parm
HOME_ARG=$($PY -m vispos.cli sitl home "$M")
if [ -n "${HOME_NORTH_M:-}" ]; then  # SITL's home elsewhere than the mission's start (north m)
  HOME_ARG=$($PY -c "from vispos.sitl.geo import home_argument; from vispos.sitl.harness import mission_scenario; from vispos.sitl.mission import load_mission; m = load_mission('$M'); print(home_argument($HOME_NORTH_M, m.start.east_m, m.start.yaw_deg, mission_scenario(m).load_rig_config().datum))")
fi
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
echo "ardurover --speedup $SPEEDUP --home $HOME_ARG; vispos sitl run $M $*" > "$OUT/command.txt"
unshare -n bash -c "ip link set lo up
  (cd $OUT && exec $AP/build/sitl/bin/ardurover --model motorboat --speedup $SPEEDUP -w \
    --defaults $P/rover.parm,$P/motorboat.parm,$V --home $HOME_ARG > $OUT/sitl.log 2>&1) &
  SITL=\$!
  sleep 3
  $PY -m vispos.cli sitl run $M --mavlink tcp:127.0.0.1:5760 --out $OUT $* 2>&1 | tee $OUT/vispos.log || true
  kill \$SITL"

"""Closed loop with an autopilot (ArduPilot Rover SITL, or the test's fake one).

Data flow: the autopilot's true pose (link.py, SIMSTATE on its clock) -> the dock frame
(geo.py, the config's datum) -> a stereo pair rendered from that pose with the scenario's
waves (scene.py) -> the pipeline -> VISION_POSITION_ESTIMATE back (the bridge) while the
mission (mission.py, as data; progress.py) sends GUIDED targets; harness.py runs it, and
results.py / plot.py make what a user looks at. ``vispos sitl`` is the command
(vispos/cli/sitl.py); docs/closed_loop.md the how-to.
"""

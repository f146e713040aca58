# The robot side of a remote pipeline: `xrtk serve remote_robot` serves a MuJoCo dual UR5e over Zenoh
# on tcp/127.0.0.1:7447; `xrtk run remote_operator` (another shell, or another machine: docs/remote.md)
# drives it. The safety layer runs here, next to the robot; the robot holds when no valid command
# arrived for serve.hold_after_s or the operator's session is lost, and moves again only after a
# fresh clutch. Another machine: listen on tcp/0.0.0.0:7447 (better: tls/, docs/remote.md).
name: remote_robot
description: "xrtk serve: a MuJoCo dual UR5e served over Zenoh on tcp/127.0.0.1:7447"
rate_hz: 90

xr:
  type: none              # the operator and its headset are on the other side of the link

robot:
  type: mujoco
  scene: dual_ur5e

# The hard limits, next to the robot. The operator's own safety layer shapes the motion within the
# defaults (20 rad/s^2, 5000 rad/s^3); these are 1.5x those, so its already limited stream passes
# unchanged (two equal jerk limiters in a row would lag each other by up to a tick's worth).
safety:
  velocity_scale: 1.0
  max_acceleration: 30.0
  max_jerk: 7500.0

zenoh:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
  multicast_scouting: false

serve:
  key: remote_robot
  hold_after_s: 0.1

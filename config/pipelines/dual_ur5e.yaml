# Dual UR5e with grippers and a pan/tilt stereo head (the paper's precision-manipulation setup), in MuJoCo.
# Grip engages each arm's clutch, the trigger closes its gripper. Cameras: head_left, head_right.
# Real headset: xr.type: pico (or quest). Real robot: docs/robots.md (robot type composite: ur + dynamixel-head).
name: dual_ur5e
description: "Operator -> arm IK (placo) -> MuJoCo dual UR5e with grippers and a stereo head"
rate_hz: 90

xr:
  type: synthetic

robot:
  type: mujoco
  scene: dual_ur5e

control:
  - type: arm-ik
    name: arms
    backend: placo
  - type: head-gimbal
    name: head

safety:
  max_xr_age_s: 0.1
  ramp_s: 1.0
  # the tool centre points stay above the table and inside reach
  workspace_min: [0.05, -0.8, 0.78]
  workspace_max: [0.95, 0.8, 1.6]

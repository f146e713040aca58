# Dual-arm mobile manipulator on an omnidirectional base (the role of the Galaxea R1-Lite), in MuJoCo.
# Arms: grip engages each clutch, trigger closes the gripper. Cameras: head_left, head_right.
name: mobile_dual_arm
description: "Operator -> arm IK -> MuJoCo dual UR5e on an omnidirectional base"
rate_hz: 90

xr:
  type: synthetic

robot:
  type: mujoco
  scene: mobile_dual_arm

control:
  - type: arm-ik
    name: arms
    backend: placo
  - type: head-gimbal
    name: head
  - type: base
    name: base

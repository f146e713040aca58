# Unitree G1 upper body (two 7-DoF arms) with elbow tracking, as in the paper's G1 demo, in MuJoCo.
# Each hand follows its controller (clutch on grip); each elbow is pulled toward the operator's
# elbow from body tracking (use source: tracker with a motion tracker serial for PICO trackers).
name: g1_upper_body
description: "Operator (controllers + body elbows) -> arm IK with elbow tasks -> MuJoCo G1 upper body"
rate_hz: 90

xr:
  type: synthetic

robot:
  type: mujoco
  scene: g1_upper_body

control:
  - type: arm-ik
    name: arms
    backend: placo
    motion_scale: 0.7  # the G1's arms reach ~0.41 m, a human's ~0.6 m
    arms:
      left:
        gripper: false
        elbow: {source: body, weight: 0.02}
      right:
        gripper: false
        elbow: {source: body, weight: 0.02}

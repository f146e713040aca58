# The default pipeline: `xrtk run` with no argument runs this.
# A scripted operator (no headset) teleoperates a simulated dual-arm UR5e in MuJoCo (headless).
# Switch to a real headset by changing one line: xr.type: pico (or quest).
name: default
description: "Simulated operator -> QP arm IK (placo) -> MuJoCo dual UR5e with grippers"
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

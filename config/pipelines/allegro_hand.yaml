# Allegro right hand (16 joints, example-robot-data model) driven by hand tracking, in MuJoCo.
# The operator's right hand (26 OpenXR joints) is retargeted onto the fingertips every tick.
name: allegro_hand
description: "Operator hand tracking -> hand retargeting -> MuJoCo Allegro hand"
rate_hz: 90

xr:
  type: synthetic

robot:
  type: mujoco
  scene: allegro_hand

control:
  - type: hand
    name: hand
    sides: [right]

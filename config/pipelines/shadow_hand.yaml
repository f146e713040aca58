# Shadow-Hand-like right hand (24 joints, 20 actuated, J1 coupled to J2) driven by hand tracking, in MuJoCo.
name: shadow_hand
description: "Operator hand tracking -> hand retargeting -> MuJoCo Shadow-like hand with coupled joints"
rate_hz: 90

xr:
  type: synthetic

robot:
  type: mujoco
  scene: shadow_hand

control:
  - type: hand
    name: hand
    sides: [right]

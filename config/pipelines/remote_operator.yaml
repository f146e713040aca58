# The operator side of a remote pipeline: a scripted operator -> arm IK (placo) -> the robot that
# `xrtk serve remote_robot` serves on tcp/127.0.0.1:7447 (start that first, in another shell).
# The robot's description (URDF included) arrives over the link. A real headset: xr.type: pico.
name: remote_operator
description: "Simulated operator -> arm IK (placo) -> remote robot (xrtk serve remote_robot on tcp/127.0.0.1:7447)"
rate_hz: 90

xr:
  type: synthetic

robot:
  type: remote
  key: remote_robot

control:
  - type: arm-ik
    name: arms
    backend: placo

zenoh:
  mode: peer
  connect: [tcp/127.0.0.1:7447]
  multicast_scouting: false

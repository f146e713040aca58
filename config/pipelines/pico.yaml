# The default pipeline with a real headset: `xrtk run pico`.
# A PICO headset running the XRoboToolkit app connects straight to xrtk (TCP 63901, announced by UDP
# discovery; `xrtk doctor` prints the address to enter) and teleoperates the simulated dual UR5e.
# Other sources by changing one line: type: quest | replay | synthetic | xrobotoolkit-sdk.
# Exposure: xrtk listens on every interface by default; see docs/xr-protocol.md (bind, allow_serials).
name: pico
description: "PICO headset (XRoboToolkit app, direct TCP 63901) -> QP arm IK (placo) -> MuJoCo dual UR5e with grippers"
rate_hz: 90

xr:
  type: pico

robot:
  type: mujoco
  scene: dual_ur5e

control:
  - type: arm-ik
    name: arms
    backend: placo

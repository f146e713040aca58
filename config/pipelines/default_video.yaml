# The default pipeline plus stereo video: the simulated head cameras, side by side, streamed to an
# XRoboToolkit headset (it connects to this PC on TCP 13579 and asks for camera "ZED" or "VR") and
# shown in a browser at http://127.0.0.1:8080/.  `xrtk run default_video`
name: default_video
description: "default + MuJoCo head stereo render -> headset (H.264, TCP 13579) and browser (MJPEG)"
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

video:
  sources:
    - type: mujoco
      name: head
      cameras: [head_left, head_right]
      width: 640          # per eye; the headset's request sets the streamed size
      height: 480
      fps: 30
  sinks:
    - type: headset       # control server on 0.0.0.0:13579, as the headset app expects
      cameras: {ZED: head, VR: head}
    - type: browser       # MJPEG on 127.0.0.1:8080
      max_fps: 15

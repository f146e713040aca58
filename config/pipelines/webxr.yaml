# No app to install: the headset's own browser (Quest 3, PICO 4 Ultra, Vision Pro) opens the page xrtk
# serves, enters VR and teleoperates the simulated dual UR5e; the robot's stereo head cameras come back
# into the headset, H.264 decoded in the page (WebCodecs) and drawn per eye.  `xrtk run webxr`
# prints the page URL with its token (and a QR code); docs/webxr.md tells how to open it on each headset
# (certificate, adb reverse, token). The page server listens on 0.0.0.0:8443 with TLS by default.
name: webxr
description: "WebXR page in the headset's browser -> QP arm IK (placo) -> MuJoCo dual UR5e; stereo head cameras (H.264) back to the page"
rate_hz: 90

xr:
  type: webxr             # bind 0.0.0.0, port 8443, tls true; the video sink shares this server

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
      width: 640          # per eye
      height: 480
      fps: 30             # the page asks for 60 (raises it up to max_fps when the machine can)
  sinks:
    - type: webxr         # over the page's /ws/video: H.264 1280x480 side by side
      cameras: [head]
      width: 1280
      height: 480
      bitrate: 4000000

safety:
  estop_button: left.secondary   # Y latches the e-stop (WebXR exposes no menu button); X re-arms

# Record demonstrations: the default pipeline (scripted operator -> arm IK -> MuJoCo dual UR5e)
# plus the robot's head camera and the lerobot recorder (LeRobotDataset v3.0, 50 fps).
# Run:  xrtk run record --duration 30        (episodes start on their own and last 10 s)
# With a headset set xr.type: pico and recorder.auto_start: false: B starts/stops an episode,
# the right stick click discards it (or Enter / d in the terminal). See docs/datasets.md.
name: record
description: "Default pipeline + head camera + LeRobot v3.0 recorder (datasets/record, 50 fps)"
task: "move both grippers through the workspace"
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
      cameras: [head_left]
      width: 424
      height: 240
      fps: 50

recorder:
  type: lerobot
  root: datasets/record
  fps: 50
  auto_start: true
  episode_s: 10

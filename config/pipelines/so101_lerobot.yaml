# LeRobot's SO-101 follower driven from a headset through the xrtk teleoperator (docs/ecosystem.md):
#   lerobot-teleoperate --robot.type=so101_follower --robot.port=/dev/ttyACM0 --robot.id=my_follower \
#     --teleop.type=xrtk --teleop.discover_packages_path=lerobot_teleoperator_xrtk --fps=30
# Right controller: hold the grip to move the gripper (clutch), the trigger closes it; left menu
# latches the e-stop. `xrtk run so101_lerobot` runs it without LeRobot (the model follows itself).
# The actions are LeRobot's so101_follower features: the arm in degrees (use_degrees, LeRobot's
# default; 0 = the URDF's zero, as LeRobot's own SO-101 kinematics reads it) and the gripper 0..100
# over the URDF joint's range.
name: so101_lerobot
description: "Headset -> arm IK (clutch, trigger gripper) -> LeRobot SO-101 follower (degrees, gripper 0..100)"
rate_hz: 30  # LeRobot's fps (lerobot-record: 30; lerobot-teleoperate's default 60: --teleop.overrides='["rate_hz=60"]')

xr:
  type: pico

robot:
  type: lerobot-teleop
  urdf: example-robot-data:so_arm_description/urdf/so101.urdf
  features:  # in the order of LeRobot's so101_follower action features
    shoulder_pan.pos: {joint: shoulder_pan}
    shoulder_lift.pos: {joint: shoulder_lift}
    elbow_flex.pos: {joint: elbow_flex}
    wrist_flex.pos: {joint: wrist_flex}
    wrist_roll.pos: {joint: wrist_roll}
    gripper.pos: {joint: gripper, unit: range_0_100}
  arms:
    right:
      joints: [shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll]
      ee_frame: gripper_frame_link
      gripper: {joint: gripper, open: 1.2, closed: -0.17}
  # where the arm is taken to be until LeRobot's loop says otherwise (send_feedback): folded at
  # rest; it is commanded there until the operator engages, so measure yours and set it
  home: {shoulder_lift: -1.7, elbow_flex: 1.6, wrist_flex: 1.2}
  velocity_limits: {shoulder_pan: 2.0, shoulder_lift: 2.0, elbow_flex: 2.0, wrist_flex: 3.0, wrist_roll: 3.0, gripper: 3.0}

control:
  - type: arm-ik
    name: arm
    backend: placo
    arms:
      # five joints: the position first, the wrist's orientation as far as it can follow
      right: {position_weight: 1.0, orientation_weight: 0.005}

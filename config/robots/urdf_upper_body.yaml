# A small desk-top upper body described by a URDF (urdf/upper_body.urdf, our own, no meshes):
# a 2-DOF neck (pan, tilt) and two 4-DOF arms (shoulder pitch, roll, yaw; elbow), 10 Dynamixel
# servos on one U2D2 (Protocol 2.0, 1 Mbps).
#
# What comes from where:
#   URDF: the kinematic chain, each joint's axis and its limits (lower/upper, velocity). A
#     joint here may leave out min_rad / max_rad (the URDF's are used) or narrow them; limits
#     wider than the URDF's, a joint the URDF does not have, or one that is not revolute are
#     refused. The URDF's joint angle is the servo's angle (0 = centre tick 2048).
#   This file: ids, servo models, the SMPL-X sources, speeds, accelerations, neutral and safety.
#
# Each joint's angle is  sign * scale * source + offset_rad  (sources as in dxl_upper_body.yaml;
# see speechact.retarget_robot.retarget): neck Y > 0 turns the head to the body's left, X > 0
# nods down; shoulder_pitch > 0 raises the arm forward, shoulder_roll > 0 raises it sideways,
# shoulder_yaw turns the elbow's bending plane, elbow > 0 flexes. The URDF's axes follow these
# conventions (the right arm's roll and yaw axes are mirrored), so both arms have sign +1 and
# the same limits. Shoulder yaw limits of +-1.2 rad clip hands held in front of the body.
#
# Check it: speechact robot check config/robots/urdf_upper_body.yaml --preview robot.png
name: urdf_upper_body
urdf: urdf/upper_body.urdf
buses:
  dxl:
    kind: dynamixel
    port: /dev/ttyUSB0
    baud: 1000000
    control_hz: 100
    bus_watchdog_ms: 100   # servos stop 100 ms after the host goes quiet
    latency_timer_ms: 16   # FTDI default; set the adapter to 1 ms for faster loops
    read_every: 3
safety:
  watchdog_ms: 300
  startup_ramp_s: 1.5
  ease_speed_fraction: 0.3
  shutdown_timeout_s: 4.0
  neutral_tolerance_rad: 0.02
# The self-collision guard: capsules from the URDF's <collision> shapes (speechact robot check
# lists them); commands that would bring two non-adjacent links closer than margin_m are stopped short.
collision:
  margin_m: 0.02
defaults:                  # XM430-W350: 4.8 rad/s no-load at 12 V; stay below it
  model: XM430-W350
  max_velocity_rad_s: 4.0
  max_acceleration_rad_s2: 40.0
joints:
  # limits from the URDF: neck_pan [-1.4, 1.4], neck_tilt [-0.6, 0.8]
  - {name: neck_pan,  id: 1, source: {rotation: [Neck, Head], order: YXZ, axis: Y}}
  - {name: neck_tilt, id: 2, source: {rotation: [Neck, Head], order: YXZ, axis: X}}

  # URDF: pitch [-0.8, 2.6], roll [-0.2, 1.6], yaw [-1.2, 1.2], elbow [0, 2.3]
  - {name: l_shoulder_pitch, id: 11, source: {direction: shoulder_pitch, arm: left}}
  - {name: l_shoulder_roll,  id: 12, neutral_rad: 0.1, source: {direction: shoulder_roll, arm: left}}
  - {name: l_shoulder_yaw,   id: 13, source: {direction: shoulder_yaw, arm: left}}
  - {name: l_elbow,          id: 14, model: XL430-W250, max_rad: 2.2, neutral_rad: 0.2,
     max_velocity_rad_s: 5.0, max_acceleration_rad_s2: 60.0,
     source: {direction: elbow, arm: left}}   # narrowed: the cable loom stops it at 2.2

  - {name: r_shoulder_pitch, id: 21, source: {direction: shoulder_pitch, arm: right}}
  - {name: r_shoulder_roll,  id: 22, neutral_rad: 0.1, source: {direction: shoulder_roll, arm: right}}
  - {name: r_shoulder_yaw,   id: 23, source: {direction: shoulder_yaw, arm: right}}
  - {name: r_elbow,          id: 24, model: XL430-W250, max_rad: 2.2, neutral_rad: 0.2,
     max_velocity_rad_s: 5.0, max_acceleration_rad_s2: 60.0,
     source: {direction: elbow, arm: right}}

# Retarget the arms by inverse kinematics on the URDF instead (retarget_robot.ik; as in
# urdf_upper_body_ik.yaml):
# ik:
#   left:  {shoulder: l_shoulder_link, elbow: l_forearm_link, wrist: l_hand_link}
#   right: {shoulder: r_shoulder_link, elbow: r_forearm_link, wrist: r_hand_link}

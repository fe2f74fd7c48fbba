# The URDF upper body (urdf_upper_body.yaml) with both arms retargeted by inverse kinematics
# (speechact.retarget_robot.ik): the arm joints are solved on the URDF's chain so that the robot's
# upper-arm and forearm directions, and its hand position scaled to the robot's size, match the
# human's in the torso frame, within the joint limits. Everything else is as in urdf_upper_body.yaml.
#
name: urdf_upper_body_ik
urdf: urdf/upper_body.urdf
ik:                        # per arm: the URDF links at the shoulder, elbow and wrist
  left:  {shoulder: l_shoulder_link, elbow: l_forearm_link, wrist: l_hand_link}
  right: {shoulder: r_shoulder_link, elbow: r_forearm_link, wrist: r_hand_link}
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

# A 14-servo Dynamixel upper body on one U2D2 (Protocol 2.0, 1 Mbps):
# neck pan/tilt/roll, a mouth that follows the speech (mouth openness), and two 5-DOF arms.
#
# Angles are the servos' radians, 0 = centre tick 2048. Each joint's angle is
#   sign * scale * source + offset_rad
# where source is the SMPL-X angle described in speechact.retarget_robot.retarget:
#   neck (Neck+Head composed, intrinsic Y-X-Z): Y > 0 turns the head to the body's left,
#     X > 0 nods down, Z > 0 tilts the right ear toward the right shoulder;
#   jaw X > 0 opens the mouth;
#   arm directions: shoulder_pitch > 0 raises the arm forward, shoulder_roll > 0 raises it
#     sideways (away from the body), shoulder_yaw turns the elbow's bending plane, elbow > 0 flexes.
# Flip `sign` where a servo is mounted the other way round, and then mirror that joint's limits
# ([min, max] -> [-max, -min]; a test checks every example's left/right pairs).
# Arm angles are retargeted relative to the rest pose, so mirrored human poses give the same
# angles on both arms here (both arms have the same signs, except the right wrist: sign -1).
# Shoulder yaw limits of +-1.2 rad clip hands held in front of the body (the forearm turned in
# across the chest needs more yaw): widen them where the arm's mechanics allow.
name: dxl_upper_body
buses:
  dxl:
    kind: dynamixel
    port: /dev/ttyUSB0
    baud: 1000000
    control_hz: 100
    bus_watchdog_ms: 100   # servos stop 100 ms after the host goes quiet
    latency_timer_ms: 16   # FTDI default; set the adapter to 1 ms for faster loops
    read_every: 3          # present positions at ~33 Hz
safety:
  watchdog_ms: 300         # no frame for 300 ms -> ease to neutral
  startup_ramp_s: 1.5
  ease_speed_fraction: 0.3
  shutdown_timeout_s: 4.0
  neutral_tolerance_rad: 0.02
defaults:                  # XM430-W350: 4.8 rad/s no-load at 12 V; stay below it
  model: XM430-W350
  max_velocity_rad_s: 4.0
  max_acceleration_rad_s2: 40.0
joints:
  - {name: neck_pan,  id: 1, min_rad: -1.4, max_rad: 1.4,
     source: {rotation: [Neck, Head], order: YXZ, axis: Y}}
  - {name: neck_tilt, id: 2, min_rad: -0.6, max_rad: 0.8,
     source: {rotation: [Neck, Head], order: YXZ, axis: X}}
  - {name: neck_roll, id: 3, min_rad: -0.5, max_rad: 0.5,
     source: {rotation: [Neck, Head], order: YXZ, axis: Z}}
  # mouth: follows the frame's mouth openness m in [0, 1] (speechact.model.face_live: speech
  # loudness against the speaker's running level, shaped by the vowel, gated by voice activity;
  # normalised per speaker so that speech uses most of the range, silence gives 0) as the jaw
  # angle m * 0.3 rad (retarget.MOUTH_OPEN_FULL_JAW_RAD), so servo = 2.0 * 0.3 * m = 0..0.6 rad:
  # closed at 0 in silence, speech p95 >= 70 % of the range (measured on the BEAT2 and LibriVox
  # test speech). Frames without a face stage (replayed motion) drive it from the SMPL-X jaw.
  - {name: mouth, id: 4, model: XL330-M288, min_rad: 0.0, max_rad: 0.6, scale: 2.0,
     max_velocity_rad_s: 6.0, max_acceleration_rad_s2: 80.0,
     source: {rotation: [Jaw], order: XYZ, axis: X}}

  - {name: l_shoulder_pitch, id: 11, min_rad: -0.8, max_rad: 2.6,
     source: {direction: shoulder_pitch, arm: left}}
  - {name: l_shoulder_roll,  id: 12, min_rad: -0.2, max_rad: 1.6, neutral_rad: 0.1,
     source: {direction: shoulder_roll, arm: left}}
  - {name: l_shoulder_yaw,   id: 13, min_rad: -1.2, max_rad: 1.2,
     source: {direction: shoulder_yaw, arm: left}}
  - {name: l_elbow,          id: 14, model: XL430-W250, min_rad: 0.0, max_rad: 2.3, neutral_rad: 0.2,
     max_velocity_rad_s: 5.0, max_acceleration_rad_s2: 60.0,
     source: {direction: elbow, arm: left}}
  - {name: l_wrist,          id: 15, model: XL430-W250, min_rad: -1.5, max_rad: 1.5,
     max_velocity_rad_s: 5.0, max_acceleration_rad_s2: 60.0,
     source: {rotation: [L_Wrist], order: XYZ, axis: X}}

  - {name: r_shoulder_pitch, id: 21, min_rad: -0.8, max_rad: 2.6,
     source: {direction: shoulder_pitch, arm: right}}
  - {name: r_shoulder_roll,  id: 22, min_rad: -0.2, max_rad: 1.6, neutral_rad: 0.1,
     source: {direction: shoulder_roll, arm: right}}
  - {name: r_shoulder_yaw,   id: 23, min_rad: -1.2, max_rad: 1.2,
     source: {direction: shoulder_yaw, arm: right}}
  - {name: r_elbow,          id: 24, model: XL430-W250, min_rad: 0.0, max_rad: 2.3, neutral_rad: 0.2,
     max_velocity_rad_s: 5.0, max_acceleration_rad_s2: 60.0,
     source: {direction: elbow, arm: right}}
  - {name: r_wrist,          id: 25, model: XL430-W250, min_rad: -1.5, max_rad: 1.5,
     max_velocity_rad_s: 5.0, max_acceleration_rad_s2: 60.0, sign: -1,
     source: {rotation: [R_Wrist], order: XYZ, axis: X}}

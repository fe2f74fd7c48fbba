# A pair of 4-DOF arms on MIT-mode CAN actuators (Damiao DM-J4310-2EC, 1 Mbit/s classic CAN).
# Each arm: shoulder pitch, shoulder roll, shoulder yaw, elbow, driven from the arm directions
# (see speechact.retarget_robot.retarget; angle = sign * scale * source + offset_rad).
#
# The right arm's pitch, roll and yaw motors are mounted mirrored (sign: -1), so its limits are
# the left arm's mirrored: [min, max] -> [-max, -min] (a test checks every example's pairs).
# Shoulder yaw limits of +-1.2 rad clip hands held in front of the body (the forearm turned in
# across the chest needs more yaw): widen them where the arm's mechanics allow.
#
# The motors' own CAN timeout must be set with the vendor tool to motor_timeout_ms, so that a
# motor disables by itself when the host dies (the simulated motors honour it).
# Damiao motors answer on their master id (default: CAN id + 0x10; override with reply_id).
name: can_mit_arms
buses:
  can:
    kind: can
    interface: socketcan
    channel: can0
    bitrate: 1000000
    control_hz: 200
    reply_timeout_ms: 5
    motor_timeout_ms: 200
    timeout_ticks: 3
safety:
  watchdog_ms: 300
  startup_ramp_s: 1.5
  ease_speed_fraction: 0.3
  shutdown_timeout_s: 4.0
  neutral_tolerance_rad: 0.03
defaults:
  model: DM-J4310
  kp: 30.0
  kd: 1.0
  max_velocity_rad_s: 3.0
  max_acceleration_rad_s2: 25.0
joints:
  - {name: l_shoulder_pitch, id: 1, min_rad: -0.8, max_rad: 2.6,
     source: {direction: shoulder_pitch, arm: left}}
  - {name: l_shoulder_roll,  id: 2, min_rad: -0.2, max_rad: 1.6, neutral_rad: 0.1,
     source: {direction: shoulder_roll, arm: left}}
  - {name: l_shoulder_yaw,   id: 3, min_rad: -1.2, max_rad: 1.2,
     source: {direction: shoulder_yaw, arm: left}}
  - {name: l_elbow,          id: 4, min_rad: 0.0, max_rad: 2.3, neutral_rad: 0.2, kp: 20.0,
     source: {direction: elbow, arm: left}}
  - {name: r_shoulder_pitch, id: 5, min_rad: -2.6, max_rad: 0.8, sign: -1,
     source: {direction: shoulder_pitch, arm: right}}
  - {name: r_shoulder_roll,  id: 6, min_rad: -1.6, max_rad: 0.2, neutral_rad: -0.1, sign: -1,
     source: {direction: shoulder_roll, arm: right}}
  - {name: r_shoulder_yaw,   id: 7, min_rad: -1.2, max_rad: 1.2, sign: -1,
     source: {direction: shoulder_yaw, arm: right}}
  - {name: r_elbow,          id: 8, min_rad: 0.0, max_rad: 2.3, neutral_rad: 0.2, kp: 20.0,
     source: {direction: elbow, arm: right}}

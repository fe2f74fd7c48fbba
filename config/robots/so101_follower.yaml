# An SO-101-style follower arm (LeRobot / TheRobotStudio): six Feetech STS3215 servos on one
# USB serial adapter (ids 1..6, 1 Mbps), driven by the SMPL-X RIGHT arm, as if the robot were
# that arm seen from behind: base pan <- how far the arm is raised sideways, shoulder lift <-
# raised forward, elbow <- elbow flexion, wrist flex / roll <- the wrist's bend and twist
# (its local rotation: the elbow's flexion does not leak into the roll). The gripper is not driven (it holds neutral_rad, half open): speech motion
# carries little reliable hand closure.
#
# Angles are the servos' radians, 0 = centre tick 2048 (4096 ticks per turn). With a LeRobot
# calibration (`calibration: my_arm.json` here, or `--calibration my_arm.json` on the command
# line) the centre is the pose held during `lerobot-calibrate` (every joint in the middle of
# its travel) and each joint's limits are narrowed to the travel recorded then.
#
# Before the first run on a real arm:
#   - check each joint's direction with a small motion and flip `sign` where it is reversed
#     (the directions depend on how the servos were assembled and calibrated);
#   - set neutral_rad to a pose where the arm rests when torque goes off (the middle pose is
#     not one: with torque off the arm falls from there under gravity).
# Limits below stay a little inside what the SO-101's joints allow (its URDF: pan +-110 deg,
# lift +-100 deg, elbow +-97 deg, wrist flex +-95 deg, wrist roll -157..163 deg).
name: so101_follower
buses:
  arm:
    kind: feetech
    port: /dev/ttyACM0       # `speechact bus scan --bus feetech:/dev/ttyACM0` to find it
    baud: 1000000
    control_hz: 100
    latency_timer_ms: 16     # FTDI/CH340 default; 1 ms makes a silent servo cheaper
    read_every: 3            # present positions at ~33 Hz
safety:
  watchdog_ms: 300           # no frame for 300 ms -> ease to neutral
  startup_ramp_s: 2.0
  ease_speed_fraction: 0.3
  shutdown_timeout_s: 4.0
  neutral_tolerance_rad: 0.03
defaults:                    # STS3215: ~4.7 rad/s no-load at 7.4 V; stay well below it
  model: sts3215
  max_velocity_rad_s: 3.0
  max_acceleration_rad_s2: 25.0
joints:
  - {name: shoulder_pan,  id: 1, min_rad: -1.8, max_rad: 1.8, sign: -1,
     source: {direction: shoulder_roll, arm: right}}
  - {name: shoulder_lift, id: 2, min_rad: -1.6, max_rad: 1.6,
     source: {direction: shoulder_pitch, arm: right}}
  - {name: elbow_flex,    id: 3, min_rad: -1.6, max_rad: 1.6,
     source: {direction: elbow, arm: right}}
  - {name: wrist_flex,    id: 4, min_rad: -1.55, max_rad: 1.55,
     source: {rotation: [R_Wrist], order: ZYX, axis: Z}}
  - {name: wrist_roll,    id: 5, min_rad: -2.6, max_rad: 2.6,
     source: {rotation: [R_Wrist], order: XYZ, axis: X}}
  - {name: gripper,       id: 6, min_rad: -0.9, max_rad: 0.9, neutral_rad: 0.0,
     source: null}

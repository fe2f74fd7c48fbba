<?xml version="1.0"?>
<!--
  speechact_upper_body: a small desk-top upper-body humanoid, written for SpeechAct
  (no meshes: every visual and collision shape is a box, cylinder or sphere).

  Frames (REP 103): x forward, y to the robot's left, z up; base_link sits at the bottom
  centre of the torso. Joint angles are the servos' angles (0 = the servo's centre tick),
  and the axes are chosen so that the angle conventions of speechact.retarget_robot.retarget
  hold on this body:
    neck_pan > 0 turns the face to the left, neck_tilt > 0 nods down;
    shoulder_pitch > 0 raises the arm forward, shoulder_roll > 0 raises it sideways (away from
    the body), shoulder_yaw turns the elbow's bending plane about the upper arm, elbow > 0
    flexes. Both arms take the same angles for mirrored poses (the right arm's roll and yaw
    axes are the mirror images of the left's).
  Rest pose (all angles 0): arms hanging straight down, forearms bending forward.

  Sizes: torso 0.20 m wide, 0.12 m deep, 0.30 m tall; shoulders 0.30 m apart; upper arm
  0.16 m, forearm 0.14 m, hand 0.06 m; head 0.14 m across. Limits: the servo's mechanical
  range in this build (velocity = the Dynamixel no-load speed: XM430-W350 4.8 rad/s,
  XL430-W250 6.0 rad/s; effort = stall torque at 12 V: 4.1 and 1.5 N m).
-->
<robot name="speechact_upper_body">
  <material name="shell"><color rgba="0.82 0.84 0.88 1"/></material>
  <material name="joint"><color rgba="0.25 0.27 0.32 1"/></material>
  <material name="face"><color rgba="0.95 0.93 0.90 1"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.15"/>
      <mass value="1.6"/>
      <inertia ixx="0.0140" iyy="0.0173" izz="0.0073" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.15"/>
      <geometry><box size="0.12 0.20 0.30"/></geometry>
      <material name="shell"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.15"/>
      <geometry><box size="0.12 0.20 0.30"/></geometry>
    </collision>
  </link>

  <!-- neck: pan (XM430-W350) then tilt (XM430-W350) -->
  <link name="neck_link">
    <inertial>
      <origin xyz="0 0 0.02"/>
      <mass value="0.12"/>
      <inertia ixx="0.00003" iyy="0.00003" izz="0.00002" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.02"/>
      <geometry><cylinder radius="0.02" length="0.04"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.02"/>
      <geometry><cylinder radius="0.02" length="0.04"/></geometry>
    </collision>
  </link>
  <joint name="neck_pan" type="revolute">
    <parent link="base_link"/>
    <child link="neck_link"/>
    <origin xyz="0 0 0.30" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.4" upper="1.4" velocity="4.8" effort="4.1"/>
  </joint>

  <link name="head_link">
    <inertial>
      <origin xyz="0.01 0 0.07"/>
      <mass value="0.35"/>
      <inertia ixx="0.00069" iyy="0.00069" izz="0.00069" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0.01 0 0.07"/>
      <geometry><sphere radius="0.07"/></geometry>
      <material name="shell"/>
    </visual>
    <visual>
      <origin xyz="0.07 0 0.07"/>
      <geometry><box size="0.01 0.09 0.05"/></geometry>
      <material name="face"/>
    </visual>
    <collision>
      <origin xyz="0.01 0 0.07"/>
      <geometry><sphere radius="0.07"/></geometry>
    </collision>
  </link>
  <joint name="neck_tilt" type="revolute">
    <parent link="neck_link"/>
    <child link="head_link"/>
    <origin xyz="0 0 0.04" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.6" upper="0.8" velocity="4.8" effort="4.1"/>
  </joint>

  <!-- left arm: shoulder pitch, roll, yaw (XM430-W350), elbow (XL430-W250) -->
  <link name="l_shoulder_link">
    <inertial>
      <mass value="0.08"/>
      <inertia ixx="0.00001" iyy="0.00001" izz="0.00001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.025" length="0.04"/></geometry>
      <material name="joint"/>
    </visual>
  </link>
  <joint name="l_shoulder_pitch" type="revolute">
    <parent link="base_link"/>
    <child link="l_shoulder_link"/>
    <origin xyz="0 0.15 0.27" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.8" upper="2.6" velocity="4.8" effort="4.1"/>
  </joint>

  <link name="l_upper_arm_link">
    <inertial>
      <mass value="0.02"/>
      <inertia ixx="0.00001" iyy="0.00001" izz="0.00001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="l_shoulder_roll" type="revolute">
    <parent link="l_shoulder_link"/>
    <child link="l_upper_arm_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.2" upper="1.6" velocity="4.8" effort="4.1"/>
  </joint>

  <link name="l_upper_arm_yaw_link">
    <inertial>
      <origin xyz="0 0 -0.08"/>
      <mass value="0.15"/>
      <inertia ixx="0.00033" iyy="0.00033" izz="0.00004" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.08"/>
      <geometry><cylinder radius="0.025" length="0.16"/></geometry>
      <material name="shell"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.08"/>
      <geometry><cylinder radius="0.025" length="0.16"/></geometry>
    </collision>
  </link>
  <joint name="l_shoulder_yaw" type="revolute">
    <parent link="l_upper_arm_link"/>
    <child link="l_upper_arm_yaw_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.2" upper="1.2" velocity="4.8" effort="4.1"/>
  </joint>

  <link name="l_forearm_link">
    <inertial>
      <origin xyz="0 0 -0.07"/>
      <mass value="0.10"/>
      <inertia ixx="0.00017" iyy="0.00017" izz="0.00002" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.07"/>
      <geometry><cylinder radius="0.022" length="0.14"/></geometry>
      <material name="shell"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.07"/>
      <geometry><cylinder radius="0.022" length="0.14"/></geometry>
    </collision>
  </link>
  <joint name="l_elbow" type="revolute">
    <parent link="l_upper_arm_yaw_link"/>
    <child link="l_forearm_link"/>
    <origin xyz="0 0 -0.16" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="2.3" velocity="6.0" effort="1.5"/>
  </joint>

  <link name="l_hand_link">
    <inertial>
      <origin xyz="0 0 -0.03"/>
      <mass value="0.05"/>
      <inertia ixx="0.00002" iyy="0.00002" izz="0.00001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.03"/>
      <geometry><box size="0.03 0.05 0.06"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.03"/>
      <geometry><box size="0.03 0.05 0.06"/></geometry>
    </collision>
  </link>
  <joint name="l_wrist_fixed" type="fixed">
    <parent link="l_forearm_link"/>
    <child link="l_hand_link"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/>
  </joint>

  <!-- right arm: the mirror image of the left (roll and yaw axes mirrored) -->
  <link name="r_shoulder_link">
    <inertial>
      <mass value="0.08"/>
      <inertia ixx="0.00001" iyy="0.00001" izz="0.00001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.025" length="0.04"/></geometry>
      <material name="joint"/>
    </visual>
  </link>
  <joint name="r_shoulder_pitch" type="revolute">
    <parent link="base_link"/>
    <child link="r_shoulder_link"/>
    <origin xyz="0 -0.15 0.27" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.8" upper="2.6" velocity="4.8" effort="4.1"/>
  </joint>

  <link name="r_upper_arm_link">
    <inertial>
      <mass value="0.02"/>
      <inertia ixx="0.00001" iyy="0.00001" izz="0.00001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="r_shoulder_roll" type="revolute">
    <parent link="r_shoulder_link"/>
    <child link="r_upper_arm_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.2" upper="1.6" velocity="4.8" effort="4.1"/>
  </joint>

  <link name="r_upper_arm_yaw_link">
    <inertial>
      <origin xyz="0 0 -0.08"/>
      <mass value="0.15"/>
      <inertia ixx="0.00033" iyy="0.00033" izz="0.00004" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.08"/>
      <geometry><cylinder radius="0.025" length="0.16"/></geometry>
      <material name="shell"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.08"/>
      <geometry><cylinder radius="0.025" length="0.16"/></geometry>
    </collision>
  </link>
  <joint name="r_shoulder_yaw" type="revolute">
    <parent link="r_upper_arm_link"/>
    <child link="r_upper_arm_yaw_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-1.2" upper="1.2" velocity="4.8" effort="4.1"/>
  </joint>

  <link name="r_forearm_link">
    <inertial>
      <origin xyz="0 0 -0.07"/>
      <mass value="0.10"/>
      <inertia ixx="0.00017" iyy="0.00017" izz="0.00002" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.07"/>
      <geometry><cylinder radius="0.022" length="0.14"/></geometry>
      <material name="shell"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.07"/>
      <geometry><cylinder radius="0.022" length="0.14"/></geometry>
    </collision>
  </link>
  <joint name="r_elbow" type="revolute">
    <parent link="r_upper_arm_yaw_link"/>
    <child link="r_forearm_link"/>
    <origin xyz="0 0 -0.16" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="2.3" velocity="6.0" effort="1.5"/>
  </joint>

  <link name="r_hand_link">
    <inertial>
      <origin xyz="0 0 -0.03"/>
      <mass value="0.05"/>
      <inertia ixx="0.00002" iyy="0.00002" izz="0.00001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.03"/>
      <geometry><box size="0.03 0.05 0.06"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.03"/>
      <geometry><box size="0.03 0.05 0.06"/></geometry>
    </collision>
  </link>
  <joint name="r_wrist_fixed" type="fixed">
    <parent link="r_forearm_link"/>
    <child link="r_hand_link"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/>
  </joint>
</robot>

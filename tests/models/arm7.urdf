<?xml version="1.0" encoding="utf-8"?>
<!-- A 7-joint test arm written for spacecl (not a product): joint frames rotated by rpy offsets, axes off the
     coordinate axes (one unnormalised, one by default), a continuous joint, fixed joints on the chain and off it,
     links without <inertial>, inertial origins with rpy, and a hand beyond the tip (prismatic, mimic fingers).
     Visuals, collisions, a transmission and package:// meshes are there to be ignored. -->
<robot name="arm7">
  <material name="grey"><color rgba="0.6 0.6 0.6 1"/></material>

  <link name="arm_base">
    <inertial>
      <origin xyz="0.01 -0.02 0.05" rpy="0.1 0.2 -0.3"/>
      <mass value="4.0"/>
      <inertia ixx="0.020" ixy="0.001" ixz="-0.002" iyy="0.025" iyz="0.0005" izz="0.018"/>
    </inertial>
    <visual><geometry><mesh filename="package://arm7_description/meshes/base.dae"/></geometry></visual>
    <collision><geometry><cylinder radius="0.08" length="0.1"/></geometry></collision>
  </link>
  <link name="mount_plate">
    <inertial>
      <origin xyz="0.0 0.0 -0.01" rpy="0 0 0.7"/>
      <mass value="1.5"/>
      <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.006" iyz="0" izz="0.009"/>
    </inertial>
  </link>
  <link name="camera_frame"/>
  <joint name="plate_joint" type="fixed">
    <parent link="arm_base"/><child link="mount_plate"/>
    <origin xyz="0 0 -0.02" rpy="0 0 0.5"/>
  </joint>
  <joint name="camera_joint" type="fixed">
    <parent link="arm_base"/><child link="camera_frame"/>
    <origin xyz="0.05 0 0.08" rpy="0 0.4 0"/>
  </joint>

  <link name="shoulder">
    <inertial>
      <origin xyz="0.0 0.01 0.06"/>
      <mass value="3.5"/>
      <inertia ixx="0.015" ixy="0.0002" ixz="0.0" iyy="0.014" iyz="-0.001" izz="0.010"/>
    </inertial>
    <visual><geometry><mesh filename="package://arm7_description/meshes/shoulder.stl" scale="0.001 0.001 0.001"/></geometry></visual>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="arm_base"/><child link="shoulder"/>
    <origin xyz="0.0 0.0 0.12" rpy="0 0 0.3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="80" velocity="1.5"/>
  </joint>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0.15 0.0 0.02" rpy="0 1.5707963267948966 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.010" ixy="0" ixz="0.0005" iyy="0.040" iyz="0" izz="0.042"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="shoulder"/><child link="upper_arm"/>
    <origin xyz="0.0 0.04 0.10" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0" upper="2.2" effort="80" velocity="1.5"/>
  </joint>

  <link name="forearm">
    <inertial>
      <origin xyz="0.12 0.01 0.0" rpy="0.3 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.006" ixy="0.0003" ixz="0" iyy="0.020" iyz="0" izz="0.021"/>
    </inertial>
  </link>
  <joint name="joint3" type="continuous">
    <parent link="upper_arm"/><child link="forearm"/>
    <origin xyz="0.30 0.0 0.0" rpy="0 0 0.2"/>
    <axis xyz="0 3 4"/>
    <limit effort="40" velocity="2.0"/>
  </joint>
  <link name="forearm_cover">
    <inertial>
      <origin xyz="0.05 0 0.03"/>
      <mass value="0.4"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0006"/>
    </inertial>
  </link>
  <joint name="cover_joint" type="fixed">
    <parent link="forearm"/><child link="forearm_cover"/>
    <origin xyz="0.1 0.03 0.02" rpy="0.2 0 0"/>
  </joint>

  <link name="wrist1">
    <inertial>
      <origin xyz="0.0 0.0 0.05"/>
      <mass value="1.8"/>
      <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.0045" iyz="0.0002" izz="0.003"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="forearm"/><child link="wrist1"/>
    <origin xyz="0.25 0.02 0.0" rpy="-1.5707963267948966 0.1 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="30" velocity="2.0"/>
  </joint>

  <link name="wrist2">
    <inertial>
      <origin xyz="0.02 0.0 0.03" rpy="0.1 -0.2 0.3"/>
      <mass value="1.2"/>
      <inertia ixx="0.002" ixy="0.0001" ixz="0" iyy="0.0025" iyz="0" izz="0.0018"/>
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="wrist1"/><child link="wrist2"/>
    <origin xyz="0 0 0.12" rpy="0.2 -0.3 0.4"/>
    <limit lower="-2.5" upper="2.5" effort="30" velocity="2.0"/>
  </joint>
  <link name="wrist2_housing">
    <inertial>
      <origin xyz="0 0 0.02"/>
      <mass value="0.6"/>
      <inertia ixx="0.0006" ixy="0" ixz="0" iyy="0.0006" iyz="0" izz="0.0004"/>
    </inertial>
  </link>
  <joint name="housing_joint" type="fixed">
    <parent link="wrist2"/><child link="wrist2_housing"/>
    <origin xyz="0 0 0.06" rpy="0 0 1.0"/>
  </joint>

  <link name="wrist3">
    <inertial>
      <origin xyz="0 0.01 0.02"/>
      <mass value="0.9"/>
      <inertia ixx="0.0012" ixy="0" ixz="0" iyy="0.0011" iyz="0" izz="0.0009"/>
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="wrist2_housing"/><child link="wrist3"/>
    <origin xyz="0 0 0.05" rpy="0 1.5707963267948966 0"/>
    <axis xyz="0.6 -0.8 0"/>
    <limit lower="-2.5" upper="2.5" effort="20" velocity="2.5"/>
  </joint>

  <link name="tool_plate">
    <inertial>
      <origin xyz="0 0 0.01"/>
      <mass value="0.5"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0007"/>
    </inertial>
  </link>
  <joint name="joint7" type="revolute">
    <parent link="wrist3"/><child link="tool_plate"/>
    <origin xyz="0 0.0 0.07" rpy="0 0 -0.6"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-2.9" upper="2.9" effort="20" velocity="2.5"/>
  </joint>
  <link name="flange"/>
  <joint name="flange_joint" type="fixed">
    <parent link="tool_plate"/><child link="flange"/>
    <origin xyz="0 0 0.02" rpy="0 0 0.785"/>
  </joint>
  <link name="gripper">
    <inertial>
      <origin xyz="0 0 0.04" rpy="0.5 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.0015" ixy="0" ixz="0" iyy="0.0012" iyz="0" izz="0.0008"/>
    </inertial>
  </link>
  <joint name="gripper_joint" type="fixed">
    <parent link="flange"/><child link="gripper"/>
    <origin xyz="0 0 0.01" rpy="3.141592653589793 0 0"/>
  </joint>

  <!-- beyond the tip (gripper): held at zero and merged into the last body -->
  <link name="finger_left">
    <inertial>
      <origin xyz="0 0.01 0.03"/>
      <mass value="0.1"/>
      <inertia ixx="0.00003" ixy="0" ixz="0" iyy="0.00003" iyz="0" izz="0.00001"/>
    </inertial>
  </link>
  <link name="finger_right">
    <inertial>
      <origin xyz="0 -0.01 0.03"/>
      <mass value="0.1"/>
      <inertia ixx="0.00003" ixy="0" ixz="0" iyy="0.00003" iyz="0" izz="0.00001"/>
    </inertial>
  </link>
  <link name="tcp"/>
  <joint name="finger_left_joint" type="prismatic">
    <parent link="gripper"/><child link="finger_left"/>
    <origin xyz="0 0.02 0.08"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
  </joint>
  <joint name="finger_right_joint" type="prismatic">
    <parent link="gripper"/><child link="finger_right"/>
    <origin xyz="0 -0.02 0.08"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
    <mimic joint="finger_left_joint"/>
  </joint>
  <joint name="tcp_joint" type="fixed">
    <parent link="gripper"/><child link="tcp"/>
    <origin xyz="0 0 0.12"/>
  </joint>

  <transmission name="joint1_transmission">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
  </transmission>
  <gazebo reference="shoulder"><material>Gazebo/Grey</material></gazebo>
</robot>

<?xml version="1.0"?>
<!-- A 4-joint test arm written for spacecl (not a product): a massless root link whose fixed child carries the
     mass (the composite base), a continuous first joint, a joint origin at exactly pitch = pi/2 (URDF's gimbal
     lock), a negative axis, a prismatic side branch on the chain (held at zero), the tip the last joint's own
     child, and a revolute joint beyond the tip (held at zero too). -->
<robot name="arm4">
  <link name="root"/>
  <link name="pedestal">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0.3"/>
      <mass value="6.0"/>
      <inertia ixx="0.05" ixy="0.002" ixz="0" iyy="0.06" iyz="0" izz="0.04"/>
    </inertial>
  </link>
  <joint name="pedestal_joint" type="fixed">
    <parent link="root"/><child link="pedestal"/>
    <origin xyz="0.02 0 0.01" rpy="0 0 1.2"/>
  </joint>
  <link name="turret">
    <inertial>
      <origin xyz="0 0 0.08"/>
      <mass value="5.0"/>
      <inertia ixx="0.03" ixy="0" ixz="0.001" iyy="0.03" iyz="0" izz="0.02"/>
    </inertial>
  </link>
  <joint name="yaw" type="continuous">
    <parent link="pedestal"/><child link="turret"/>
    <origin xyz="0 0 0.12"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="boom">
    <inertial>
      <origin xyz="0.25 0 0" rpy="0 1.5707963267948966 0"/>
      <mass value="6.0"/>
      <inertia ixx="0.12" ixy="0" ixz="0" iyy="0.12" iyz="0" izz="0.01"/>
    </inertial>
  </link>
  <joint name="pitch" type="revolute">
    <parent link="turret"/><child link="boom"/>
    <origin xyz="0 0 0.15" rpy="0 1.5707963267948966 0"/>
    <axis xyz="0 -1 0"/>
    <limit effort="10" lower="-1.8" upper="1.9" velocity="1.0"/>
  </joint>
  <link name="slider">
    <inertial>
      <mass value="0.8"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <joint name="slider_joint" type="prismatic">
    <parent link="boom"/><child link="slider"/>
    <origin xyz="0.2 0.05 0" rpy="0.4 0 0"/>
    <axis xyz="1 0 0"/>
    <limit effort="10" lower="0" upper="0.3" velocity="0.1"/>
  </joint>
  <link name="forearm">
    <inertial>
      <origin xyz="0.2 0.0 0.01"/>
      <mass value="3.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.04" iyz="0" izz="0.04"/>
    </inertial>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="boom"/><child link="forearm"/>
    <origin xyz="0.5 0 0" rpy="-0.3 0 0.5"/>
    <axis xyz="0 0 1"/>
    <limit effort="10" lower="-2.5" upper="2.5" velocity="1.2"/>
  </joint>
  <link name="hand">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0.2 0.1 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <joint name="wrist" type="revolute">
    <parent link="forearm"/><child link="hand"/>
    <origin xyz="0.4 0 0" rpy="0 -1.5707963267948966 0"/>
    <axis xyz="0.0 0.7071067811865476 0.7071067811865476"/>
    <limit effort="10" lower="-2.5" upper="2.5" velocity="1.5"/>
  </joint>
  <link name="camera">
    <inertial>
      <origin xyz="0 0.02 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/>
    </inertial>
  </link>
  <joint name="camera_pan" type="revolute">
    <parent link="hand"/><child link="camera"/>
    <origin xyz="0.03 0 0.05" rpy="0 0 0.7"/>
    <axis xyz="0 0 1"/>
    <limit effort="10" lower="-1" upper="1" velocity="1"/>
  </joint>
</robot>

<?xml version="1.0"?>
<!--
  A 4-link planar arm (issue 15 item 5; our own numbers, not a real robot): links of 0.30, 0.25,
  0.20 and 0.15 m (reach 0.90 m), thin rods of 2.2, 1.8, 1.2 and 0.6 kg, a 1.5 kg base (7.3 kg
  in all), 400 W SEAs at joints 1-2 and 200 W at joints 3-4 (planar4_arm.actuators.yaml).
  Same conventions as reference_arm.urdf (docs/robot_model.md, "Robot files"): world z up, the
  arm in the x-y plane of base (+90 deg about world x), links along -y at q = 0, izz = m l^2/12
  (ixx = iyy = izz, they do not enter planar motion), ee = the payload frame, limit effort =
  continuous torque, velocity = no-load speed.
-->
<robot name="planar4_arm">
  <link name="world"/>
  <joint name="mount" type="fixed">
    <parent link="world"/><child link="base"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
  </joint>
  <link name="base">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="65" velocity="4"/>
  </joint>
  <link name="link1">
    <!-- l = 0.3 m, m = 2.2 kg, c = 0.15 m, izz = m l^2 / 12 -->
    <inertial><origin xyz="0 -0.15 0" rpy="0 0 0"/><mass value="2.2"/>
      <inertia ixx="0.0165" ixy="0" ixz="0" iyy="0.0165" iyz="0" izz="0.0165"/></inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 -0.3 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="3.141592653589793" effort="65" velocity="4"/>
  </joint>
  <link name="link2">
    <!-- l = 0.25 m, m = 1.8 kg, c = 0.125 m, izz = m l^2 / 12 -->
    <inertial><origin xyz="0 -0.125 0" rpy="0 0 0"/><mass value="1.8"/>
      <inertia ixx="0.009375" ixy="0" ixz="0" iyy="0.009375" iyz="0" izz="0.009375"/></inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 -0.25 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="3.141592653589793" effort="36" velocity="6.5"/>
  </joint>
  <link name="link3">
    <!-- l = 0.2 m, m = 1.2 kg, c = 0.1 m, izz = m l^2 / 12 -->
    <inertial><origin xyz="0 -0.1 0" rpy="0 0 0"/><mass value="1.2"/>
      <inertia ixx="0.004000000000000001" ixy="0" ixz="0" iyy="0.004000000000000001" iyz="0" izz="0.004000000000000001"/></inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="0 -0.2 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.5707963267948966" upper="1.5707963267948966" effort="36" velocity="6.5"/>
  </joint>
  <link name="link4">
    <!-- l = 0.15 m, m = 0.6 kg, c = 0.075 m, izz = m l^2 / 12 -->
    <inertial><origin xyz="0 -0.075 0" rpy="0 0 0"/><mass value="0.6"/>
      <inertia ixx="0.001125" ixy="0" ixz="0" iyy="0.001125" iyz="0" izz="0.001125"/></inertial>
  </link>
  <joint name="ee_mount" type="fixed">
    <parent link="link4"/><child link="ee"/>
    <origin xyz="0 -0.15 0" rpy="0 0 0"/>
  </joint>
  <link name="ee"/>
</robot>

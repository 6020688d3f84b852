<?xml version="1.0"?>
<!--
  The reference arm of the seed paper (shared/docs/robot-model.md): three planar links, the one
  source of truth of its kinematics, inertias and joint limits, read by purpose_robot.description
  together with reference_arm.actuators.yaml.

  Conventions (docs/robot_model.md, "Robot files"):
  - world (the root link) is REP 103's world: z up, gravity along its -z.
  - base is the arm's plane frame: the arm moves in its x-y plane, joints rotate about its +z,
    q = 0 hangs straight down along its -y. The mount rotates it by +90 deg about world x, so base
    +y is world +z (up) and gravity is along base -y, as in seed eq. 1.
  - Link i runs from its joint along its -y; joint i+1 sits l_i down it; the CoM is c_i = l_i / 2
    down it; izz = m l^2 / 12 (a thin rod). For a planar arm only izz enters the dynamics; ixx and
    iyy are set equal to izz so the tensor is valid for every simulator.
  - ee is the payload frame: a massless leaf on a fixed joint at the tip of link 3 (the payload is
    a point mass at its origin, given at run time).
  - limit effort = the continuous torque (Nm), velocity = the actuator's no-load speed (rad/s);
    the planning speed caps are in the actuator file.
-->
<robot name="reference_arm">
  <link name="world"/>
  <joint name="mount" type="fixed">
    <parent link="world"/><child link="base"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
  </joint>
  <link name="base">
    <!-- the joint-1 actuator, fixed to the ground: counts only towards the 7 kg total -->
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="65" velocity="4"/>
  </joint>
  <link name="link1">
    <!-- l1 = 0.35 m, m1 = 2.5 kg, c1 = 0.175 m, izz = m l^2 / 12 -->
    <inertial><origin xyz="0 -0.175 0" rpy="0 0 0"/><mass value="2.5"/>
      <inertia ixx="0.02552083333333333" ixy="0" ixz="0" iyy="0.02552083333333333" iyz="0"
               izz="0.02552083333333333"/></inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 -0.35 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="3.141592653589793" effort="65" velocity="4"/>
  </joint>
  <link name="link2">
    <!-- l2 = 0.30 m, m2 = 2.0 kg, c2 = 0.15 m -->
    <inertial><origin xyz="0 -0.15 0" rpy="0 0 0"/><mass value="2"/>
      <inertia ixx="0.015" ixy="0" ixz="0" iyy="0.015" iyz="0" izz="0.015"/></inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 -0.3 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="3.141592653589793" effort="36" velocity="6.5"/>
  </joint>
  <link name="link3">
    <!-- l3 = 0.21 m, m3 = 1.0 kg, c3 = 0.105 m -->
    <inertial><origin xyz="0 -0.105 0" rpy="0 0 0"/><mass value="1"/>
      <inertia ixx="0.0036749999999999994" ixy="0" ixz="0" iyy="0.0036749999999999994" iyz="0"
               izz="0.0036749999999999994"/></inertial>
  </link>
  <joint name="ee_mount" type="fixed">
    <parent link="link3"/><child link="ee"/>
    <origin xyz="0 -0.21 0" rpy="0 0 0"/>
  </joint>
  <link name="ee"/>
</robot>

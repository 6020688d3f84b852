# Series-elastic actuators for the Franka Emika Panda (panda.urdf), one block per URDF joint.
# The Panda's own drives are not series-elastic; these are ours, sized to its published limits
# (joint_limits.yaml of franka_description: 87 Nm / 2.175 rad/s at joints 1-4, 12 Nm /
# 2.61 rad/s at joints 5-7): the continuous torque is the published effort limit, the no-load
# speed sits above the published velocity limit and the planning cap below it. The 7000 Nm/rad
# spring of joints 1-4 is the joint stiffness franka_arm.xacro states (dynamics K="7000"); the
# wrist's 1500 Nm/rad deflects 8 mrad at 12 Nm. The torque-loop gains are the reference arm's,
# not tuned for these springs and inertias (issue 15 item 4). Units are in the key names
# (docs/robot_model.md, "Robot files").
format: purpose-actuators/1
robot:
  base_frame: panda_link0     # z up, fixed to the world at the identity
  payload_frame: panda_link8  # the flange
  gravity_mps2: 9.81          # along -z of the URDF's root link (world)
joints:
  panda_joint1: &big
    power_w: 400
    gear_ratio: 100
    rotor_inertia_kgm2: 5.0e-5
    spring_stiffness_nm_rad: 7000
    spring_damping_nms_rad: 1.0
    peak_torque_nm: 130
    continuous_torque_nm: 87
    no_load_speed_rad_s: 3.0
    gear_viscous_nms_rad: 1.0
    gear_coulomb_nm: 2.0
    motor_encoder_counts: 16384
    link_encoder_counts: 524288
    torque_kp: 9.0
    torque_kd_s: 0.045
    torque_derivative_filter_hz: 200
    dob_cutoff_hz: 30
    planning_speed_cap_rad_s: 2.0
  panda_joint2: *big
  panda_joint3: *big
  panda_joint4: *big
  panda_joint5: &wrist
    power_w: 100
    gear_ratio: 100
    rotor_inertia_kgm2: 1.0e-5
    spring_stiffness_nm_rad: 1500
    spring_damping_nms_rad: 0.2
    peak_torque_nm: 20
    continuous_torque_nm: 12
    no_load_speed_rad_s: 3.6
    gear_viscous_nms_rad: 0.2
    gear_coulomb_nm: 0.5
    motor_encoder_counts: 16384
    link_encoder_counts: 524288
    torque_kp: 9.0
    torque_kd_s: 0.045
    torque_derivative_filter_hz: 200
    dob_cutoff_hz: 30
    planning_speed_cap_rad_s: 2.4
  panda_joint6: *wrist
  panda_joint7: *wrist

# Series-elastic actuators of the 4-link planar arm (planar4_arm.urdf), one block per URDF joint.
# Units are in the key names (docs/robot_model.md, "Robot files"). Joints 1-2 carry the reference
# arm's 400 W SEA, joints 3-4 its 200 W SEA (values justified in docs/sea_driver_sim.md); joint 4
# gets the 200 W unit's 5 rad/s planning cap.
format: purpose-actuators/1
robot:
  base_frame: base          # the arm's plane frame (x-y plane, gravity along its -y)
  payload_frame: ee         # the payload is a point mass at this frame's origin
  gravity_mps2: 9.81        # magnitude, along -z of the URDF's root link (world)
joints:
  joint1: &sea400
    power_w: 400
    gear_ratio: 100
    rotor_inertia_kgm2: 5.0e-5
    spring_stiffness_nm_rad: 4000
    spring_damping_nms_rad: 1.0
    peak_torque_nm: 120
    continuous_torque_nm: 65
    no_load_speed_rad_s: 4.0
    gear_viscous_nms_rad: 1.0
    gear_coulomb_nm: 2.0
    motor_encoder_counts: 16384
    link_encoder_counts: 524288
    torque_kp: 9.0
    torque_kd_s: 0.045
    torque_derivative_filter_hz: 200
    dob_cutoff_hz: 30
    planning_speed_cap_rad_s: 3.0     # below the 4 rad/s no-load speed: back-EMF margin
  joint2: *sea400
  joint3: &sea200
    power_w: 200
    gear_ratio: 100
    rotor_inertia_kgm2: 2.5e-5
    spring_stiffness_nm_rad: 2000
    spring_damping_nms_rad: 0.5
    peak_torque_nm: 70
    continuous_torque_nm: 36
    no_load_speed_rad_s: 6.5
    gear_viscous_nms_rad: 0.5
    gear_coulomb_nm: 1.0
    motor_encoder_counts: 16384
    link_encoder_counts: 524288
    torque_kp: 9.0
    torque_kd_s: 0.045
    torque_derivative_filter_hz: 200
    dob_cutoff_hz: 30
    planning_speed_cap_rad_s: 5.0     # the paper's cap of joint 3
  joint4: *sea200

"""Simulated series-elastic-actuator (SEA) driver of the purpose arm.

Pure core (no rclpy): :mod:`sea_driver_sim.sim` (PyBullet arm + SEA physics),
:mod:`sea_driver_sim.torque_loop` (PD + disturbance-observer torque control),
:mod:`sea_driver_sim.watchdog` and :mod:`sea_driver_sim.commands` (input checks).
The ROS 2 shell is :mod:`sea_driver_sim.node` (``python -m sea_driver_sim``).
See ``docs/sea_driver_sim.md``.
"""

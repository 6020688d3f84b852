"""Every test process, and every ROS 2 process a test starts, stays on loopback DDS."""

from purpose_ros import localhost

# Before anything imports rclpy: the profile is checked and the variables set for this process
# (children inherit them).
localhost.configure(domain_id=int(__import__("os").environ.get("PURPOSE_TEST_DOMAIN_ID", "43")))

"""Shared ROS 2 plumbing of the project: localhost-only DDS (``localhost``)."""

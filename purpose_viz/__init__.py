"""Markers of the arm, its velocity and force ellipses and the plan (issue 17, item 1).

``purpose_viz.markers`` is the ROS-free core (numpy); ``purpose_viz.node`` the thin node shell
(``python -m purpose_viz``). See docs/visualization.md.
"""

"""Markers of the arm, its velocity and force ellipses and the plan (issue 17, item 1).

``purpose_viz.markers`` is the ROS-free geometry (numpy), ``purpose_viz.spec`` the markers as
plain data (namespaces, types, colours, frame ``world``), ``purpose_viz.node`` the live node
(``python -m purpose_viz``), ``purpose_viz.bag`` adds the same markers to a recorded bag
(``python -m purpose_viz.bag SRC DST``), ``purpose_viz.render`` draws a bag's markers to a PNG
(``python -m purpose_viz.render BAG OUT.png --at T``); ``layouts/purpose.foxglove-layout.json``
is the Foxglove layout. See docs/visualization.md.
"""

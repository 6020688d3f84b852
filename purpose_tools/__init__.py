"""The project's tools as an importable package (the commands in ``scripts/`` and the installed
``purpose-*`` commands are thin entry points into these modules; docs/tools.md lists them).

Orchestration: :mod:`~purpose_tools.stack` (run the graph; ``purpose-stack``), :mod:`~purpose_tools.graph`
(start/stop children, loopback socket checks), :mod:`~purpose_tools.netns` (``--split-hosts``),
:mod:`~purpose_tools.restart` (``--restart-failed``), :mod:`~purpose_tools.scenarios` (``--scenario``),
:mod:`~purpose_tools.request` (one planning request; ``purpose-request``).
Introspection: :mod:`~purpose_tools.introspect`, :mod:`~purpose_tools.topic` (``purpose-topic``),
:mod:`~purpose_tools.node` (``purpose-node``), :mod:`~purpose_tools.demo_publisher`.
Recording and bags: :mod:`~purpose_tools.record` (``purpose-record``), :mod:`~purpose_tools.bag_loss`,
:mod:`~purpose_tools.bag_recover` (``purpose-bag-recover``), :mod:`~purpose_tools.bag_info`
(``purpose-bag-info``), :mod:`~purpose_tools.analyze_bag` and :mod:`~purpose_tools.bag_analysis`
(``purpose-bag``), :mod:`~purpose_tools.synthetic_run`. Docs: :mod:`~purpose_tools.parameter_docs`.

The ROS command-line modules (topic, node, request, record, demo_publisher) confine DDS to
loopback when imported (``purpose_ros.localhost.configure()`` before ``import rclpy``).
"""

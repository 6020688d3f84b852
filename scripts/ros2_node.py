#!/usr/bin/env python3
"""ros2 node list / info for this project's loopback graph.

Entry point only: the code is ``purpose_tools.node``; installed as ``purpose-node``.
"""

from purpose_tools.node import main

if __name__ == "__main__":
    raise SystemExit(main())

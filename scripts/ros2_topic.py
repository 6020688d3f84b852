#!/usr/bin/env python3
"""ros2 topic list / info / echo / hz for this project's loopback graph.

Entry point only: the code is ``purpose_tools.topic``; installed as ``purpose-topic``.
"""

from purpose_tools.topic import main

if __name__ == "__main__":
    raise SystemExit(main())

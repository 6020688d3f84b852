#!/usr/bin/env python3
"""What a bag holds: topics, counts, time span; --verify reads every message.

Entry point only: the code is ``purpose_tools.bag_info``; installed as ``purpose-bag-info``.
"""

from purpose_tools.bag_info import main

if __name__ == "__main__":
    raise SystemExit(main())

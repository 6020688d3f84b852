#!/usr/bin/env python3
"""Send one planning request to a running planner node and print the result.

Entry point only: the code is ``purpose_tools.request``; installed as ``purpose-request``.
"""

from purpose_tools.request import main

if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""Record topics of the graph into a crash-safe MCAP bag.

Entry point only: the code is ``purpose_tools.record``; installed as ``purpose-record``.
"""

from purpose_tools.record import main

if __name__ == "__main__":
    raise SystemExit(main())

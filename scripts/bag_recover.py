#!/usr/bin/env python3
"""Make a bag cut short by a crash readable (index and metadata.yaml).

Entry point only: the code is ``purpose_tools.bag_recover``; installed as ``purpose-bag-recover``.
"""

from purpose_tools.bag_recover import main

if __name__ == "__main__":
    raise SystemExit(main())

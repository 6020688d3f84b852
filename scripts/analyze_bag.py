#!/usr/bin/env python3
"""Plan vs measured from a recorded run: metrics, figures, the HTML report.

Entry point only: the code is ``purpose_tools.analyze_bag``; installed as ``purpose-bag``.
"""

from purpose_tools.analyze_bag import main

if __name__ == "__main__":
    raise SystemExit(main())

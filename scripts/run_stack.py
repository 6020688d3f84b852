#!/usr/bin/env python3
"""Run the whole graph: driver, tracker, planner (and recorder), plan one task, execute it, report.

Entry point only: the code is ``purpose_tools.stack``; installed as ``purpose-stack``.
"""

from purpose_tools.stack import main

if __name__ == "__main__":
    raise SystemExit(main())

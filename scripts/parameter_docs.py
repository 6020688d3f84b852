#!/usr/bin/env python3
"""Write docs/parameters.md from the nodes' parameter tables (--check: exit 1 if out of date).

Entry point only: the code is ``purpose_tools.parameter_docs``. ``--help`` lists the options.
"""

from purpose_tools.parameter_docs import main

if __name__ == "__main__":
    raise SystemExit(main())

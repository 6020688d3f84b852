#!/usr/bin/env python3
"""Draw the robot figures of the README and docs/robot_model.md (docs/img/robot_<robot>_<task>.png).

Entry point only: the code is ``purpose_tools.plot_robots``. ``--help`` lists the options.
"""

from purpose_tools.plot_robots import main

if __name__ == "__main__":
    raise SystemExit(main())

"""``python -m purpose_control [--ros-args ...]``: run the tracker node."""

from purpose_control.node import main

if __name__ == "__main__":
    raise SystemExit(main())

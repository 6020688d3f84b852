"""``python -m purpose_viz [--ros-args ...]``: run the marker node."""

from purpose_viz.node import main

if __name__ == "__main__":
    raise SystemExit(main())

"""``ros2 run hdforce_ros hdforce``: the hdforce command.

Calls :func:`hdforce.cli.main` with the command line
(``--ros-args ...`` included) and exits with its status.
"""

from __future__ import annotations

import sys

from hdforce_ros import load_main


def main() -> int:
    """Run ``hdforce.cli.main``; returns its exit status."""
    return int(load_main("hdforce.cli", "hdforce")())


if __name__ == "__main__":
    sys.exit(main())

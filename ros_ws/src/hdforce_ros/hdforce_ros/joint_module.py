"""``ros2 run hdforce_ros joint_module``: the joint module lifecycle node (hdforce-joint-module).

Calls :func:`hdforce.nodes.joint_module_main.main` with the command line (``--ros-args ...``
included) and exits with its status.
"""

from __future__ import annotations

import sys

from hdforce_ros import load_main


def main() -> int:
    """Run ``hdforce.nodes.joint_module_main.main``; returns its exit status."""
    return int(load_main("hdforce.nodes.joint_module_main", "joint_module")())


if __name__ == "__main__":
    sys.exit(main())

"""``ros2 run hdforce_ros sim_bridge``: the MuJoCo simulation bridge (hdforce-sim-bridge).

Calls :func:`hdforce_sim.bridge_main.main` with the command line
(``--ros-args ...`` included) and exits with its status.
"""

from __future__ import annotations

import sys

from hdforce_ros import load_main


def main() -> int:
    """Run ``hdforce_sim.bridge_main.main``; returns its exit status."""
    return int(load_main("hdforce_sim.bridge_main", "sim_bridge")())


if __name__ == "__main__":
    sys.exit(main())

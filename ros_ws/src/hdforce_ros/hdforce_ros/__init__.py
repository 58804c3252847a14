"""ROS 2 entry points of hdforce (``ros2 run hdforce_ros <executable>``).

This package holds no node code: each executable calls the ``main`` of the hdforce project,
which must be importable from the Python that runs ROS 2 (``pip install`` the project):

``joint_module``
    :func:`hdforce.nodes.joint_module_main.main` (same as ``hdforce-joint-module``).
``sim_bridge``
    :func:`hdforce_sim.bridge_main.main` (same as ``hdforce-sim-bridge``).
``hdforce``
    :func:`hdforce.cli.main` (the ``hdforce`` command).

When hdforce cannot be imported, the executables exit with status 2 and one line saying so.
The configurations are installed in ``share/hdforce_ros/config`` (see :func:`config_dir`).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["config_dir", "load_main"]


def config_dir() -> Path:
    """``share/hdforce_ros/config`` of the install space that holds this package.

    Uses ``ament_index_python`` (the ament resource index) when it is importable; that is how
    ``ros2 run`` finds packages too.

    Returns
    -------
    pathlib.Path
        Directory with ``config_a.yaml`` and ``config_b.yaml``.
    """
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("hdforce_ros")) / "config"


def load_main(module: str, prog: str) -> Callable[..., int]:
    """Import ``module`` and return its ``main``; exit 2 with one line when hdforce is missing.

    Parameters
    ----------
    module : str
        Dotted module name in the hdforce project, e.g. ``"hdforce.nodes.joint_module_main"``.
    prog : str
        Executable name used in the error line.

    Returns
    -------
    Callable[..., int]
        The module's ``main(argv=None) -> int``.
    """
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        root = (exc.name or "").split(".")[0]
        if root not in ("hdforce", "hdforce_sim"):
            raise
        print(f"{prog}: cannot import {module} ({exc}); install the hdforce project into this "
              "Python (pip install <hdforce repository root>)", file=sys.stderr)
        raise SystemExit(2) from None
    main: Callable[..., int] = mod.main
    return main

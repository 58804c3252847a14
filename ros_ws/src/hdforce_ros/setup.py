"""ament_python package ``hdforce_ros``: ROS 2 entry points that call the hdforce project's mains.

The code lives in the hdforce project (``src/hdforce``, ``sim_bridge/hdforce_sim``), installed in
the same Python environment; this package only registers executables under
``lib/hdforce_ros`` (for ``ros2 run``), the ament index marker, ``package.xml`` and the
configurations under ``share/hdforce_ros/config``.
"""

from pathlib import Path

from setuptools import setup

package_name = "hdforce_ros"
here = Path(__file__).resolve().parent


def _configs() -> list[str]:
    """The robot configurations, relative to this file: ``config/*.yaml``.

    ``config/`` beside this file is a symbolic link to the repository's ``config/`` directory
    (the one source of the configurations); colcon builds from a symlinked source tree as well.
    """
    found = sorted(str(p.relative_to(here)) for p in (here / "config").glob("*.yaml"))
    if not found:
        raise SystemExit(f"hdforce_ros: no configuration in {here / 'config'} (it must link to "
                         "the hdforce repository's config/ directory)")
    return found


setup(
    name=package_name,
    version="0.1.0",
    packages=[package_name],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", _configs()),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="hdforce developers",
    maintainer_email="hdforce@example.com",
    description="ROS 2 entry points of hdforce (joint module node, MuJoCo bridge, hdforce CLI)",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "joint_module = hdforce_ros.joint_module:main",
            "sim_bridge = hdforce_ros.sim_bridge:main",
            "hdforce = hdforce_ros.cli:main",
        ],
    },
)

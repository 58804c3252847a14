"""Shared test setup: an isolated ROS 2 domain, private rclpy contexts, executor helpers.

Before anything imports rclpy, this sets

* ``ROS_DOMAIN_ID`` to a test-unique value derived from the pid (1..200), unless
  ``HDFORCE_TEST_DOMAIN_ID`` is set (then that value is used), so that concurrent test runs on
  the machine never see each other's topics. Under pytest-xdist (``make test`` runs two
  workers) the value comes from the controlling process's pid and the worker's number, so that
  the two workers of one run never share a domain;
* ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the user set a value (docs/design.md §4).

Subprocesses started by tests inherit both through :func:`ros_env`.

Executors: docs/design.md §4 found ``EventsExecutor.spin()`` broken and ``MultiThreadedExecutor``
stalling in this build, so the helpers spin a ``SingleThreadedExecutor`` with ``spin_once``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import pytest


def _test_domain_id() -> str:
    explicit = os.environ.get("HDFORCE_TEST_DOMAIN_ID")
    if explicit:
        return explicit
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")  # "gw0", "gw1", ... under xdist
    if worker.startswith("gw") and worker[2:].isdigit():
        # Workers are children of the controlling pytest: one base per run, one slot per worker.
        return str(1 + (os.getppid() % 50) * 4 + int(worker[2:]) % 4)
    return str(1 + os.getpid() % 200)


os.environ["ROS_DOMAIN_ID"] = _test_domain_id()
if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


#: Test files whose tests start a graph of several processes (or network namespaces). Under
#: pytest-xdist they all run in one worker, one after the other, so that two multi-process
#: graphs never share the 2 cores; the other worker runs everything else meanwhile.
PROCESS_GRAPH_FILES = frozenset({
    "test_bag_ros.py", "test_bench_platform.py", "test_faults.py", "test_faults_hostile.py",
    "test_graph.py", "test_graph_realistic.py", "test_hosts_netns.py", "test_identification.py",
    "test_rejoin.py",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Group the multi-process tests for ``--dist loadgroup`` (see PROCESS_GRAPH_FILES)."""
    for item in items:
        if item.path.name in PROCESS_GRAPH_FILES:
            item.add_marker(pytest.mark.xdist_group("process_graphs"))


def ros_env() -> dict[str, str]:
    """A copy of the environment with this test run's ROS domain and discovery range."""
    return dict(os.environ)


@pytest.fixture
def ros_context() -> Iterator[Any]:
    """A private, initialized rclpy Context; shut down after the test.

    Nodes created on it must be destroyed by the test (or by :func:`spin_until` users) before
    the fixture shuts the context down; leftover nodes are destroyed with the context.
    """
    import rclpy
    from rclpy.context import Context

    from hdforce.ros_common import ensure_local_discovery

    ensure_local_discovery()
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        if ctx.ok():
            rclpy.shutdown(context=ctx)


def make_executor(ctx: Any, nodes: Sequence[Any]) -> Any:
    """A SingleThreadedExecutor bound to ``ctx`` with ``nodes`` added."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    for node in nodes:
        ex.add_node(node)
    return ex


def spin_until(executor: Any, done: Callable[[], bool], timeout: float,
               step: float = 0.01) -> bool:
    """Spin ``executor`` with ``spin_once`` until ``done()`` or ``timeout`` wall seconds.

    Returns
    -------
    bool
        ``done()`` at the end (False on timeout).
    """
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=step)
    return True


@pytest.fixture
def spin() -> Callable[..., bool]:
    """The :func:`spin_until` helper, as a fixture."""
    return spin_until


def offline_baseline(config: Any, duration: float, gains_file: Any) -> Any:
    """The free-space baseline of ``config`` from the middleware-free loop, saved where
    :func:`hdforce.nodes.graph.ensure_baseline` keeps it; its path.

    The same law in the same lockstep, without the graph: the torques agree with an in-process
    graph run's to ~1e-11 N·m (measured) at a fifth of its wall time. Tests whose subject is
    not the baseline (faults, rejoin, hostile traffic, namespaces) use it;
    ``tests/test_graph.py`` and ``tests/test_bag_ros.py`` still record theirs through the graph.
    """
    from hdforce.closed_loop import simulate
    from hdforce.gains import load_gains
    from hdforce.nodes.graph import baseline_from_record, baseline_key, cache_dir

    key = baseline_key(config, duration)
    path = cache_dir() / "baselines" / f"{config.name}-{key}.npz"
    if not path.exists():
        rec = simulate(config, duration, constrained=False,
                       gains=load_gains(gains_file, config))
        path.parent.mkdir(parents=True, exist_ok=True)
        # two test workers may compute the same baseline: save() writes aside and renames
        baseline_from_record(config, rec, key).save(path)
    return path

"""Separate hosts on one machine: one Linux network namespace per node of a run.

``hdforce run --hosts netns`` puts every node of the run (the bridge, each joint module, the
recorder) in a network namespace of its own, created for the run and removed afterwards. The
namespaces are joined by veth pairs to a Linux bridge that lives in a further namespace (the
run's *switch*), so nothing of the run is created in the machine's own network namespace and
two runs never share a name or an address:

* namespace names ``hdf<tag>-<node>`` and ``hdf<tag>-switch``, with a run-specific ``tag``;
* in each node's namespace: ``lo`` up, ``eth0`` (veth) with ``10.213.<octet>.<k>/24`` and a
  multicast route (``224.0.0.0/4 dev eth0``) for DDS discovery; its peer ``p<k>`` is a port of
  the bridge ``br0`` in the switch namespace (multicast snooping off: every port sees the
  discovery multicast);
* the processes of the nodes run under ``ip netns exec`` with
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` and ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (Fast
  DDS's shared-memory transport would otherwise carry the data between processes of one
  machine past the virtual network, and a cut link would cut nothing). Processes outside the
  namespaces keep ``LOCALHOST``.

The command builders are plain functions of a :class:`NetnsPlan`; :func:`namespaces` is the
context manager that runs them and owns the teardown (also on an exception, Ctrl-C or
SIGTERM); :func:`entered` moves the calling thread into a namespace (the recorder runs in a
fresh process of the runner, moved into its namespace).
"""

from __future__ import annotations

import ctypes
import os
import secrets
import signal
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from hdforce.errors import HdforceError

#: Discovery range and transports inside the namespaces.
NAMESPACE_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
#: Interface of a node's namespace (its end of the veth pair).
NODE_IF = "eth0"
_CLONE_NEWNET = 0x40000000


class NetnsError(HdforceError):
    """The run's namespaces cannot be created (not permitted, no ``ip``)."""


@dataclass(frozen=True)
class NetnsPlan:
    """Names and addresses of one run's namespaces.

    Attributes
    ----------
    tag : str
        Run-specific part of every name (lowercase hex).
    octet : int
        Third octet of the run's subnet ``10.213.<octet>.0/24``.
    nodes : tuple of str
        The nodes, one namespace each; node ``k`` gets the address ``.(k + 1)``.
    """

    tag: str
    octet: int
    nodes: tuple[str, ...]

    @property
    def prefix(self) -> str:
        """Prefix of every namespace name of the run."""
        return f"hdf{self.tag}-"

    @property
    def switch(self) -> str:
        """The namespace of the run's bridge ``br0``."""
        return f"{self.prefix}switch"

    @property
    def subnet(self) -> str:
        return f"10.213.{self.octet}.0/24"

    def namespace(self, node: str) -> str:
        """The namespace of ``node``."""
        if node not in self.nodes:
            raise KeyError(node)
        return f"{self.prefix}{node}"

    def address(self, node: str) -> str:
        """``node``'s address (no prefix length)."""
        return f"10.213.{self.octet}.{self.nodes.index(node) + 1}"

    @property
    def all_namespaces(self) -> tuple[str, ...]:
        return (self.switch, *(self.namespace(n) for n in self.nodes))


def make_plan(nodes: Sequence[str], tag: str | None = None,
              octet: int | None = None) -> NetnsPlan:
    """A plan with a fresh random tag and subnet unless given.

    Raises
    ------
    ValueError
        More than 250 nodes, a repeated node, or a node name that is not letters, digits, ``_``.
    """
    nodes = tuple(nodes)
    if len(set(nodes)) != len(nodes) or not 0 < len(nodes) <= 250:
        raise ValueError(f"nodes must be 1..250 distinct names, got {nodes}")
    for n in nodes:
        if not n or not all(c.isalnum() or c == "_" for c in n):
            raise ValueError(f"node name {n!r}: letters, digits and _ only")
    return NetnsPlan(tag=tag if tag is not None else secrets.token_hex(3),
                     octet=octet if octet is not None else 1 + secrets.randbelow(254),
                     nodes=nodes)


def setup_commands(plan: NetnsPlan) -> list[list[str]]:
    """The ``ip`` commands that create the run's network, in order."""
    sw = plan.switch
    cmds = [["ip", "netns", "add", sw],
            ["ip", "-n", sw, "link", "set", "lo", "up"],
            ["ip", "-n", sw, "link", "add", "br0", "type", "bridge", "mcast_snooping", "0"],
            ["ip", "-n", sw, "link", "set", "br0", "up"]]
    for k, node in enumerate(plan.nodes):
        ns = plan.namespace(node)
        port = f"p{k}"
        cmds += [["ip", "netns", "add", ns],
                 ["ip", "-n", ns, "link", "set", "lo", "up"],
                 ["ip", "-n", sw, "link", "add", port, "type", "veth", "peer", "name", NODE_IF,
                  "netns", ns],
                 ["ip", "-n", sw, "link", "set", port, "master", "br0"],
                 ["ip", "-n", sw, "link", "set", port, "up"],
                 ["ip", "-n", ns, "addr", "add", f"{plan.address(node)}/24", "dev", NODE_IF],
                 ["ip", "-n", ns, "link", "set", NODE_IF, "up"],
                 ["ip", "-n", ns, "route", "add", "224.0.0.0/4", "dev", NODE_IF]]
    return cmds


def teardown_commands(plan: NetnsPlan) -> list[list[str]]:
    """The commands that remove the run's namespaces (their veths and the bridge go along)."""
    return [["ip", "netns", "delete", ns] for ns in reversed(plan.all_namespaces)]


def exec_prefix(plan: NetnsPlan, node: str) -> list[str]:
    """The argv prefix that runs a command in ``node``'s namespace."""
    return ["ip", "netns", "exec", plan.namespace(node)]


def cut_link_command(plan: NetnsPlan, node: str) -> list[str]:
    """The command that cuts ``node``'s link to the run's network (``eth0`` down)."""
    return ["ip", "-n", plan.namespace(node), "link", "set", NODE_IF, "down"]


def namespace_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` for a process inside the namespaces (SUBNET discovery, UDP only)."""
    return {**env, **NAMESPACE_ENV}


def list_namespaces() -> list[str]:
    """Names of the machine's named network namespaces (``ip netns list``)."""
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False)
    return [line.split()[0] for line in out.stdout.splitlines() if line.strip()]


def _run(cmd: list[str]) -> None:
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=30)
    except FileNotFoundError:
        raise NetnsError("--hosts netns needs the `ip` command (iproute2), not found") from None
    if p.returncode != 0:
        err = (p.stderr.strip().splitlines() or ["exit status " + str(p.returncode)])[-1]
        if cmd[:3] == ["ip", "netns", "add"] and ("ermission" in err or "not permitted" in err):
            raise NetnsError(f"--hosts netns: `ip netns add` is not permitted ({err}); it needs "
                             f"root (or CAP_SYS_ADMIN and CAP_NET_ADMIN)")
        raise NetnsError(f"--hosts netns: `{' '.join(cmd)}` failed: {err}")


def teardown(plan: NetnsPlan) -> list[str]:
    """Remove what exists of the run's namespaces; the ones that could not be removed.

    A process still running in one of them (an orphan of a runner that was killed) is sent
    SIGKILL first: it was started by this run, and would keep the namespace alive unnamed.
    """
    existing = set(list_namespaces())
    for ns in plan.all_namespaces:
        if ns not in existing:
            continue
        out = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True,
                             check=False, timeout=30)
        for pid in out.stdout.split():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ValueError, ProcessLookupError, PermissionError):
                pass
    left: list[str] = []
    for cmd in teardown_commands(plan):
        p = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=30)
        if p.returncode != 0 and cmd[-1] in list_namespaces():
            left.append(cmd[-1])
    return left


@contextmanager
def namespaces(nodes: Sequence[str]) -> Iterator[NetnsPlan]:
    """Create one namespace per node (see the module docstring); remove them on exit.

    The teardown runs on a normal exit, an exception, Ctrl-C (KeyboardInterrupt) and SIGTERM
    (turned into KeyboardInterrupt while the default handler is installed).

    Raises
    ------
    NetnsError
        The namespaces cannot be created (one line: e.g. not root).
    """
    plan = make_plan(nodes)

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.getsignal(signal.SIGTERM)
    if old in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, on_term)
    try:
        for cmd in setup_commands(plan):
            _run(cmd)
        yield plan
    finally:
        try:
            left = teardown(plan)
        finally:
            if old in (signal.SIG_DFL, None):
                signal.signal(signal.SIGTERM, old)
        if left:
            raise NetnsError(f"--hosts netns: could not remove namespace(s) {', '.join(left)} "
                             f"(`ip netns delete NAME`)")


def _setns(fd: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, _CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise NetnsError(f"setns: {os.strerror(err)}")


@contextmanager
def entered(namespace: str) -> Iterator[None]:
    """Run the calling thread (and the threads it starts) in ``namespace`` meanwhile."""
    home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        target = os.open(f"/run/netns/{namespace}", os.O_RDONLY)
        try:
            _setns(target)
        finally:
            os.close(target)
        try:
            yield
        finally:
            _setns(home)
    finally:
        os.close(home)


@contextmanager
def environ(values: dict[str, str]) -> Iterator[None]:
    """``os.environ`` updated with ``values`` meanwhile (restored on exit)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

"""Binding a node to its peer's publishers: authenticated samples and flood-proof queues.

The encoder samples a joint module acts on must come from the bridge it is bound to, and the
commands the bridge applies from that joint's module. rclpy 7.1.6 (Jazzy) does not give the
publisher's GID with a received message (its message info holds only ``source_timestamp``,
``received_timestamp``, ``publication_sequence_number`` and ``reception_sequence_number``), so a
subscriber cannot tell which writer sent a message, and a node name in the graph can be forged
by any process on the domain. The binding is therefore done on the message itself:

* **Per-run link key.** The runner (``hdforce run``) draws a random 256-bit key for each run
  and hands it to the bridge and the modules in a file only its user can read
  (``--link-key-file``). Every encoder and command message carries, in ``header.frame_id``, a
  keyed BLAKE2b tag (a MAC; 128 bits, hex) over the topic name, the stamp and every field
  (names, positions, velocities, efforts). A receiver with a key rejects and counts every
  message whose tag does not verify (``unauthenticated``) before it touches any state; a peer
  restarted with the same key is bound again with no handshake. Without a key (nodes started by
  hand without ``--link-key-file``) nothing is verified, as before.
* **Flood-proof queues.** A keep-last reader history is shared by every writer of a topic, so
  with depth 1 a foreign writer's flood evicted the bridge's sample before the module took it.
  :data:`BOUND_QOS` keeps 1000 samples, and :func:`drain` takes every queued message in one
  callback (``take`` without a pass through the executor: ~10x cheaper per message), so the
  real sample is taken before a flood can push it out of the history.

See ``docs/threat_model.md`` for what this does and does not protect.
"""

from __future__ import annotations

import array
import hashlib
import hmac
import os
import secrets
import struct
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hdforce.errors import HdforceError

if TYPE_CHECKING:
    from hdforce.wire import JointStateFields
from hdforce.ros_common import reliable_qos

#: Key length (bytes) of a run's link key.
KEY_BYTES = 32
#: Hex characters of a tag in ``header.frame_id`` (128 bits).
TAG_CHARS = 32
_BIG_ENDIAN = sys.byteorder == "big"
#: Most messages taken by one :func:`drain` (keeps a callback bounded under a flood).
MAX_DRAIN = 5000

#: The bound topics' subscriptions (encoders at a module, commands at the bridge): reliable,
#: keep last 1000 (a flood must push 1000 messages between the real sample's arrival and its
#: take to evict it; :func:`drain` takes them at tens of thousands per second).
BOUND_QOS = reliable_qos(1000)


class LinkKeyError(HdforceError):
    """A link key file that cannot be used (missing, unreadable, too short)."""


def new_key() -> bytes:
    """A fresh random link key (:data:`KEY_BYTES` bytes)."""
    return secrets.token_bytes(KEY_BYTES)


def write_key_file(key: bytes, path: Path) -> Path:
    """Write ``key`` (hex) to ``path``, readable and writable by the owner only (0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return path


def read_key_file(path: str | Path) -> bytes:
    """The key of a link key file (hex, at least 16 bytes); LinkKeyError otherwise."""
    try:
        text = Path(path).read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise LinkKeyError(f"{path}: cannot read the link key file: "
                           f"{type(exc).__name__}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise LinkKeyError(f"{path}: a link key file holds one line of hex digits") from None
    if not 16 <= len(key) <= 64:
        raise LinkKeyError(f"{path}: the link key is {len(key)} bytes; 16 to 64 needed")
    return key


def _floats(values: Any) -> bytes:
    """Length and little-endian IEEE doubles of a float sequence (rclpy gives array('d'))."""
    if not isinstance(values, array.array) or values.typecode != "d":
        values = array.array("d", values)
    if _BIG_ENDIAN:
        values = array.array("d", values)
        values.byteswap()
    data: bytes = struct.pack("<I", len(values)) + values.tobytes()
    return data


class LinkAuth:
    """Signs and verifies the messages of the bound topics with a run's link key.

    Parameters
    ----------
    key : bytes
        The run's link key.
    """

    def __init__(self, key: bytes) -> None:
        if not 16 <= len(key) <= 64:
            raise LinkKeyError(f"a link key is 16 to 64 bytes, got {len(key)}")
        self._key = bytes(key)

    def tag(self, msg: Any, topic: str) -> str:
        """The hex tag of a sensor_msgs/JointState ``msg`` on ``topic``."""
        s = msg.header.stamp
        return self.tag_fields(topic, int(s.sec), int(s.nanosec), msg.name, msg.position,
                               msg.velocity, msg.effort)

    def tag_fields(self, topic: str, sec: int, nanosec: int, names: Sequence[str],
                   position: Sequence[float], velocity: Sequence[float],
                   effort: Sequence[float]) -> str:
        """The hex tag of a JointState given by its fields (the raw CDR path,
        :mod:`hdforce.wire`); the same tag as :meth:`tag` of the message object."""
        joined = "\x00".join(names).encode("utf-8", "surrogatepass")
        data = b"".join((
            topic.encode(), b"\x00", struct.pack("<iI", sec, nanosec),
            struct.pack("<I", len(joined)), joined,
            _floats(position), _floats(velocity), _floats(effort)))
        return hashlib.blake2b(data, key=self._key, digest_size=TAG_CHARS // 2).hexdigest()

    def sign(self, msg: Any, topic: str) -> None:
        """Write the tag of ``msg`` on ``topic`` into ``msg.header.frame_id``."""
        msg.header.frame_id = self.tag(msg, topic)

    def verify(self, msg: Any, topic: str) -> bool:
        """True when ``msg.header.frame_id`` is the tag of ``msg`` on ``topic``."""
        got = msg.header.frame_id
        if len(got) != TAG_CHARS:
            return False
        try:
            return hmac.compare_digest(got, self.tag(msg, topic))
        except (struct.error, TypeError, ValueError, OverflowError):
            return False

    def verify_fields(self, fields: JointStateFields, topic: str) -> bool:
        """:meth:`verify` of a :class:`hdforce.wire.JointStateFields`."""
        got = fields.frame_id
        if len(got) != TAG_CHARS:
            return False
        try:
            return hmac.compare_digest(got, self.tag_fields(
                topic, fields.sec, fields.nanosec, fields.names, fields.position,
                fields.velocity, fields.effort))
        except (struct.error, TypeError, ValueError, OverflowError):
            return False


def drain(subscription: Any, handle: Callable[[Any], None]) -> int:
    """Take every message queued on ``subscription`` and hand each to ``handle``.

    Called at the end of a subscription's callback, so that a flood on the topic is consumed
    at the cost of a ``take`` per message instead of an executor pass per message.

    Returns
    -------
    int
        Messages taken (at most :data:`MAX_DRAIN`).
    """
    taken = 0
    sub_handle = subscription.handle
    msg_type = subscription.msg_type
    raw = bool(getattr(subscription, "raw", False))   # bytes for a raw subscription
    while taken < MAX_DRAIN:
        with sub_handle:
            got = sub_handle.take_message(msg_type, raw)
        if got is None:
            break
        taken += 1
        handle(got[0])
    return taken

"""Recordings as rosbag2 bags (MCAP storage), with CRTK names, for the ROS 2 tools.

``BagWriter`` takes the same rows as ``bridge.recording.RowWriter`` (one per follower
sample, ``COLUMNS``) and writes the messages ``bridge.ros_messages.RowMessages`` builds from
them (the topics, types, frames and units are listed there), so a bag holds exactly what the
CSV of the same run holds, and what the live ROS 2 view (``bridge.ros_view``) publishes.

Bag time is the message stamp: the follower's clock (``t_s``) plus ``clock_offset_ns``:
``sher-teleop record`` passes the wall clock's offset from the monotonic clock at start, so
the bag shows real dates; the study's bags keep simulated time from 0. Messages are
serialised with ``rosbags`` (pure Python, no ROS needed), which also computes each type's
RIHS01 hash for the bag's metadata.
"""

from __future__ import annotations

from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer

from bridge.ros_messages import (  # noqa: F401  (re-exported: the bag's vocabulary)
    CRTK_STATE,
    DIAGNOSTICS_PERIOD_NS,
    JOINT_NAMES,
    OPERATING_STATE,
    OPERATING_STATE_MSG,
    RowMessages,
    check_namespace,
    default_namespace,
    typestore,
)
from common.errors import SherTeleopError


class BagWriter:
    """Writes rows of ``bridge.recording.COLUMNS`` to a rosbag2 bag directory (MCAP storage).

    Same interface as ``RowWriter`` (``write``, ``flush``, ``close``, ``rows``, ``path``). The
    bag is complete (``metadata.yaml`` written) only after ``close``; MCAP's chunks written
    before a crash can be recovered with ``ros2 bag reindex``.
    """

    def __init__(self, path: str | Path, namespace: str = "SHER21", clock_offset_ns: int = 0,
                 frame_prefix: str | None = None) -> None:  # fmt: skip
        self.path = Path(path)
        if self.path.exists():
            raise SherTeleopError(f"cannot write the bag {self.path}: it exists; rosbag2 writes a new directory.")
        if not self.path.parent.is_dir():
            raise SherTeleopError(f"cannot write {self.path}: the directory {self.path.parent} does not exist.")
        self.mapping = RowMessages(namespace, clock_offset_ns, frame_prefix)
        ns = self.namespace = self.mapping.namespace
        self.offset_ns = self.mapping.offset_ns
        self.frame_spatial, self.frame_body = self.mapping.frame_spatial, self.mapping.frame_body
        self.store = self.mapping.store
        self.rows = 0
        self._writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)  # Jazzy writes 8; later read it
        try:
            self._writer.open()
        except Exception as exc:  # rosbags raises its own WriterError for an existing or unwritable path
            raise SherTeleopError(f"cannot write the bag {self.path}: {exc}") from exc
        self._connections = {}
        for topic, msgtype in self.topics().items():
            self._connections[topic] = self._writer.add_connection(
                f"/{ns}/{topic}", msgtype, typestore=self.store, serialization_format="cdr"
            )
        self._writer.set_custom_data("sher_teleop.clock_offset_ns", str(self.offset_ns))

    @staticmethod
    def topics() -> dict[str, str]:
        """Topic (under the namespace) -> ROS 2 type."""
        return RowMessages.topics()

    def messages(self, cells) -> list[tuple[str, int, object]]:
        """(topic, bag time ns, message) for one row."""
        return self.mapping.messages(cells)

    def write(self, cells) -> None:
        for topic, t_ns, msg in self.mapping.messages(cells):
            self._writer.write(self._connections[topic], t_ns, self.mapping.serialize(msg))
        self.rows += 1

    def flush(self) -> None:
        """MCAP chunks are written as they fill; nothing to hand over in between."""

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""rosbag2 reading (MCAP and sqlite3) and writing (MCAP or sqlite3) through rosbags, without ROS.

Custom unpose_msgs types are registered from the .msg files in ``msg_defs/`` so bags written here
embed full message definitions and open in any ROS 2 tool.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Self

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from unpose_core.io.errors import BagError

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator
    from types import TracebackType

    from rosbags.typesys.store import Typestore

Storage = Literal["mcap", "sqlite3"]
_MSG_PACKAGES = ("unpose_msgs", "tf2_msgs", "vision_msgs")


def loop_shifts(first_ns: int, last_ns: int, count: int, loops: int) -> list[int]:
    """Time shift of each pass of frames played ``loops`` times (the first shift is 0).

    ``count`` evenly spaced frames from ``first_ns`` to ``last_ns``; each pass starts one frame period
    after the last ended.
    """
    span = last_ns - first_ns
    period = span // max(count - 1, 1)
    return [k * (span + period) for k in range(max(loops, 1))]


def msg_definition_dirs() -> list[Path]:
    """Where the .msg files of our packages are looked for, first match wins.

    ``$UNPOSE_MSG_DEFS`` (a folder holding ``<pkg>/msg``), the repository's ``msg_defs/``, then the
    ``share/<pkg>/msg`` of the current prefix (where the colcon/cmake build installs them).
    """
    dirs = []
    if env := os.environ.get("UNPOSE_MSG_DEFS"):
        dirs.append(Path(env))
    dirs.append(Path(__file__).resolve().parents[2] / "msg_defs")
    dirs.append(Path(sys.prefix) / "share")
    return dirs


@cache
def typestore() -> Typestore:
    """ROS 2 Jazzy types plus unpose_msgs (and tf2_msgs, vision_msgs), shared by every bag reader and writer."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for package in _MSG_PACKAGES:
        folder = next((d / package / "msg" for d in msg_definition_dirs() if (d / package / "msg").is_dir()),
                      None)
        if folder is None:
            if package == "unpose_msgs":
                msg = f"cannot find the unpose_msgs .msg files in any of {msg_definition_dirs()}"
                raise BagError(msg)
            continue
        for path in sorted(folder.glob("*.msg")):
            types.update(get_types_from_msg(path.read_text(), f"{package}/msg/{path.stem}"))
    store.register(types)
    return store


@dataclass(frozen=True)
class BagMessage:
    """One serialized message of a bag."""

    topic: str
    msgtype: str
    """ROS 2 type name, e.g. ``sensor_msgs/msg/Image``."""
    log_time_ns: int
    """Time the recorder wrote it (not the header stamp)."""
    rawdata: bytes
    """CDR bytes with encapsulation header, publishable as is by rclpy."""


class BagReader:
    """Read a rosbag2 folder (or a bare .mcap / .db3 file) of either storage.

    Every failure of the underlying reader, truncated files included, becomes a BagError that names
    the bag.
    """

    def __init__(self, path: Path | str) -> None:
        """Open the bag; raises BagError if it is missing or unreadable."""
        self.path = Path(path)
        if not self.path.exists():
            msg = f"bag {self.path} does not exist"
            raise BagError(msg)
        try:
            self._reader = AnyReader([self.path], default_typestore=typestore())
            self._reader.open()
        except Exception as err:  # noqa: BLE001
            msg = f"cannot open bag {self.path}: {err} (truncated or not a rosbag2?)"
            raise BagError(msg) from None

    def __enter__(self) -> Self:
        """Use the open reader in a ``with`` block."""
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Close the bag, also on an error."""
        self.close()

    def close(self) -> None:
        """Release the files."""
        self._reader.close()

    @property
    def topics(self) -> dict[str, tuple[str, int]]:
        """``topic -> (msgtype, message count)``."""
        return {name: (info.msgtype or "", info.msgcount) for name, info in self._reader.topics.items()}

    @property
    def duration_ns(self) -> int:
        """Time between the first and last message."""
        return int(self._reader.duration)

    def require_topics(self, topics: Iterable[str]) -> None:
        """Raise BagError listing any of ``topics`` that the bag lacks, and what it has."""
        missing = [t for t in topics if t not in self.topics]
        if missing:
            msg = f"bag {self.path} lacks topics {missing}; it has {sorted(self.topics)}"
            raise BagError(msg)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages in log-time order, optionally only of ``topics`` (which must all exist)."""
        wanted = list(topics) if topics is not None else None
        if wanted is not None:
            self.require_topics(wanted)
        connections = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        try:
            for conn, log_time, raw in self._reader.messages(connections=connections):
                yield BagMessage(conn.topic, conn.msgtype, int(log_time), bytes(raw))
        except BagError:
            raise
        except Exception as err:  # noqa: BLE001
            msg = f"bag {self.path} is truncated or corrupt: {err}"
            raise BagError(msg) from None

    def deserialize(self, message: BagMessage) -> object:
        """Decode one message into a rosbags message object (same field names as rclpy's)."""
        try:
            return self._reader.deserialize(message.rawdata, message.msgtype)
        except Exception as err:  # noqa: BLE001
            msg = f"cannot decode a {message.msgtype} on {message.topic} in {self.path}: {err}"
            raise BagError(msg) from None


class BagWriter:
    """Write a new rosbag2 bag with full message definitions; use as a context manager."""

    def __init__(self, path: Path | str, storage: Storage = "mcap") -> None:
        """Prepare to write ``path`` (a folder that must not exist yet)."""
        self.path = Path(path)
        plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=plugin)
            self._writer.open()
        except Exception as err:  # noqa: BLE001
            msg = f"cannot create bag {self.path}: {err}"
            raise BagError(msg) from None
        self._connections: dict[str, object] = {}
        self.store = typestore()

    def __enter__(self) -> Self:
        """Use the open writer in a ``with`` block."""
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Finish the bag, also on an error."""
        self.close()

    def close(self) -> None:
        """Finish the file and its metadata.yaml."""
        self._writer.close()

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare a topic before writing to it."""
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=self.store)

    def write(self, topic: str, log_time_ns: int, message: object) -> None:
        """Serialize a rosbags message object and write it."""
        conn = self._connections[topic]
        raw = self.store.serialize_cdr(message, conn.msgtype)  # type: ignore[attr-defined]
        self._writer.write(conn, log_time_ns, raw)  # type: ignore[arg-type]

    def write_raw(self, topic: str, log_time_ns: int, rawdata: bytes) -> None:
        """Write already serialized CDR bytes (e.g. copied from another bag)."""
        self._writer.write(self._connections[topic], log_time_ns, rawdata)  # type: ignore[arg-type]

"""Bag writer: Jazzy layout, exact CDR bytes, splitting, metadata always written (see the package
docstring)."""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import yaml

from startracker_align.bags.enums import JAZZY_METADATA_VERSION, STORAGES, Storage
from startracker_align.bags.errors import BagError
from startracker_align.bags.serialization import jazzy_typestore, type_description_hash
from startracker_align.core.atomic import write_text_atomic
from startracker_align.bags.qos import qos_metadata_v9, qos_to_rosbags

_NS_PER_S: int = 1_000_000_000
_INT64_MAX: int = 2**63 - 1


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: list[Any]
    type_hash: str
    message_count: int = 0


@dataclass
class _FileInfo:
    path: str
    start_ns: int = _INT64_MAX
    end_ns: int = 0
    message_count: int = 0
    payload_bytes: int = 0

    def as_metadata(self) -> dict[str, Any]:
        start = self.start_ns if self.message_count else 0
        return {
            'path': self.path,
            'starting_time': {'nanoseconds_since_epoch': start},
            'duration': {'nanoseconds': max(0, self.end_ns - start) if self.message_count else 0},
            'message_count': self.message_count,
        }


@dataclass
class _Part:
    writer: Any
    staging_dir: Path
    info: _FileInfo
    connections: dict[str, Any] = field(default_factory=dict)


class BagWriter:
    """Write a rosbag2 (Jazzy, metadata v9) bag; use as a context manager.

    Args:
        path: bag directory to create; must not exist.
        storage: ``"mcap"`` (default, as Jazzy) or ``"sqlite3"``.
        split_size_bytes: start a new storage file before the payload bytes of the current one
            would exceed this (> 0); ``None`` = no size limit.
        split_duration_s: start a new storage file when a message's log time is this many
            seconds (> 0) or more after the first message of the current file; ``None`` = no
            duration limit.
        ros_distro: value of ``ros_distro`` in ``metadata.yaml``; default ``$ROS_DISTRO`` or
            ``"jazzy"`` (rosbag2 also takes it from ``ROS_DISTRO``).

    Raises:
        BagError: unknown storage, non-positive split limit, or ``path`` exists.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        storage: Storage | str = Storage.MCAP,
        split_size_bytes: int | None = None,
        split_duration_s: float | None = None,
        *,
        ros_distro: str | None = None,
    ) -> None:
        if storage not in STORAGES:
            raise BagError(f"unknown storage {storage!r}: expected one of {', '.join(STORAGES)}")
        if split_size_bytes is not None and not split_size_bytes > 0:
            raise BagError(f'split_size_bytes must be > 0 or None, got {split_size_bytes!r}')
        if split_duration_s is not None and not split_duration_s > 0:
            raise BagError(f'split_duration_s must be > 0 or None, got {split_duration_s!r}')
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f'bag path {str(self.path)!r} exists already; not overwriting')
        self.storage = Storage(storage)
        self.split_size_bytes = None if split_size_bytes is None else int(split_size_bytes)
        self.split_duration_ns = (
            None if split_duration_s is None else int(round(split_duration_s * _NS_PER_S))
        )
        self.ros_distro = ros_distro or os.environ.get('ROS_DISTRO') or 'jazzy'
        self._topics: dict[str, _Topic] = {}
        self._files: list[_FileInfo] = []
        self._part: _Part | None = None
        self._opened = False
        self._closed = False

    # -- context manager ----------------------------------------------------------------------

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> Literal[False]:
        # Close even on an exception: every message accepted so far stays in the bag.
        self.close()
        return False

    # -- public API -----------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """``True`` between :meth:`open` and :meth:`close`."""
        return self._opened and not self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far (all topics, all files)."""
        return sum(t.message_count for t in self._topics.values())

    @property
    def payload_bytes(self) -> int:
        """CDR payload bytes written so far (all files)."""
        return sum(f.payload_bytes for f in self._all_files())

    @property
    def topic_message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {name: t.message_count for name, t in self._topics.items()}

    @property
    def file_count(self) -> int:
        """Storage files started so far."""
        return len(self._all_files())

    def open(self) -> None:
        """Create the bag directory and the first storage file."""
        if self._opened:
            raise BagError(f'bag {str(self.path)!r} is already open')
        try:
            self.path.mkdir(parents=True)
        except FileExistsError:
            raise BagError(
                f'bag path {str(self.path)!r} exists already; not overwriting'
            ) from None
        except OSError as exc:
            raise BagError(f'cannot create bag directory {str(self.path)!r}: {exc}') from None
        self._opened = True
        self._start_part()

    def add_topic(
        self,
        name: str,
        msgtype: str,
        offered_qos: Sequence[Any] | None = None,
        *,
        type_hash: str | None = None,
    ) -> None:
        """Register a topic before writing to it.

        Args:
            name: absolute topic name, e.g. ``"/st1/attitude"``.
            msgtype: ``"pkg/msg/Type"``; must be a Jazzy standard type (its message definition
                and hash come from the rosbags typestore).
            offered_qos: publisher QoS profiles (see :func:`qos_to_rosbags`); ``None`` = none.
            type_hash: RIHS01 hash reported by the publishers; must equal the typestore's.

        Raises:
            BagError: writer not open, bad name, unknown type, a hash mismatch, or ``name``
                already registered with another type.
        """
        self._check_open()
        if not isinstance(name, str) or not name.startswith('/') or name.endswith('/'):
            raise BagError(f"topic name must be absolute like '/ns/topic', got {name!r}")
        known_hash = type_description_hash(msgtype)
        if type_hash and type_hash != known_hash:
            raise BagError(
                f'topic {name}: type hash {type_hash} of {msgtype} differs from the Jazzy '
                f'definition {known_hash}'
            )
        qos = [qos_to_rosbags(p) for p in (offered_qos or [])]
        if name in self._topics:
            if self._topics[name].msgtype != msgtype:
                raise BagError(
                    f'topic {name} already registered with type {self._topics[name].msgtype}, '
                    f'got {msgtype}'
                )
            return
        topic = _Topic(name, msgtype, qos, known_hash)
        self._topics[name] = topic
        assert self._part is not None
        self._add_connection(self._part, topic)

    def set_offered_qos(self, name: str, offered_qos: Sequence[Any]) -> None:
        """Replace the offered QoS profiles of topic ``name`` recorded in ``metadata.yaml``.

        For publishers that appear after :meth:`add_topic`. The per-file copies (MCAP channel
        metadata, sqlite3 ``topics`` table) of storage files already started keep the profiles
        known when the file was started.

        Raises:
            BagError: unknown topic or profile.
        """
        if name not in self._topics:
            raise BagError(f'topic {name!r} was not added; call add_topic first')
        self._topics[name].qos = [qos_to_rosbags(p) for p in offered_qos]

    def offered_qos(self, name: str) -> list[Any]:
        """The offered QoS profiles of topic ``name`` (``rosbags.interfaces.Qos``)."""
        if name not in self._topics:
            raise BagError(f'topic {name!r} was not added; call add_topic first')
        return list(self._topics[name].qos)

    def has_topic(self, name: str) -> bool:
        """``True`` if ``name`` was registered with :meth:`add_topic`."""
        return name in self._topics

    def write(
        self, topic: str, cdr_bytes: bytes | bytearray | memoryview, log_time_ns: int
    ) -> None:
        """Store one message: the exact bytes, with the given log time.

        Args:
            topic: a topic registered with :meth:`add_topic`.
            cdr_bytes: serialized message (CDR with encapsulation header), stored unchanged.
            log_time_ns: log (receive) time, integer nanoseconds since the epoch, >= 0.

        Raises:
            BagError: writer not open, unknown topic, non-bytes data or bad log time.
        """
        self._check_open()
        if topic not in self._topics:
            raise BagError(f'topic {topic!r} was not added; call add_topic first')
        if not isinstance(cdr_bytes, (bytes, bytearray, memoryview)):
            raise BagError(f'cdr_bytes must be bytes, got {type(cdr_bytes).__name__}')
        if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int):
            raise BagError(f'log_time_ns must be an int (ns), got {type(log_time_ns).__name__}')
        if not 0 <= log_time_ns <= _INT64_MAX:
            raise BagError(f'log_time_ns must be in [0, 2^63), got {log_time_ns}')
        data = bytes(cdr_bytes)
        if self._should_split(len(data), log_time_ns):
            self._roll()
        part = self._part
        assert part is not None
        try:
            part.writer.write(part.connections[topic], log_time_ns, data)
        except Exception as exc:
            raise BagError(f'cannot write to bag {str(self.path)!r}: {exc}') from None
        info = part.info
        info.message_count += 1
        info.payload_bytes += len(data)
        info.start_ns = min(info.start_ns, log_time_ns)
        info.end_ns = max(info.end_ns, log_time_ns)
        self._topics[topic].message_count += 1

    def close(self) -> None:
        """Finish the current storage file and write ``metadata.yaml``; idempotent."""
        if not self._opened or self._closed:
            return
        self._closed = True
        try:
            self._finish_part()
        finally:
            self._write_metadata()

    # -- internals ------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if not self._opened:
            raise BagError(f"bag {str(self.path)!r} is not open; use 'with BagWriter(...)'")
        if self._closed:
            raise BagError(f'bag {str(self.path)!r} is closed')

    def _all_files(self) -> list[_FileInfo]:
        return self._files + ([self._part.info] if self._part is not None else [])

    def _should_split(self, size: int, log_time_ns: int) -> bool:
        assert self._part is not None
        info = self._part.info
        if info.message_count == 0:
            return False
        if self.split_size_bytes is not None and info.payload_bytes + size > self.split_size_bytes:
            return True
        return (
            self.split_duration_ns is not None
            and log_time_ns - info.start_ns >= self.split_duration_ns
        )

    def _start_part(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        index = len(self._files)
        stem = f'{self.path.name}_{index}'
        staging = self.path / stem
        plugin = StoragePlugin.MCAP if self.storage is Storage.MCAP else StoragePlugin.SQLITE3
        writer = Writer(staging, version=JAZZY_METADATA_VERSION, storage_plugin=plugin)
        try:
            writer.open()
        except Exception as exc:
            raise BagError(f'cannot create storage file in {str(self.path)!r}: {exc}') from None
        part = _Part(writer, staging, _FileInfo(stem + self.storage.suffix))
        self._part = part
        for topic in self._topics.values():
            self._add_connection(part, topic)

    def _add_connection(self, part: _Part, topic: _Topic) -> None:
        try:
            part.connections[topic.name] = part.writer.add_connection(
                topic.name,
                topic.msgtype,
                typestore=jazzy_typestore(),
                offered_qos_profiles=topic.qos,
            )
        except Exception as exc:
            raise BagError(f'cannot add topic {topic.name} to the bag: {exc}') from None

    def _finish_part(self) -> None:
        part, self._part = self._part, None
        if part is None:
            return
        self._files.append(part.info)
        part.writer.close()
        produced = part.staging_dir / part.info.path
        produced.replace(self.path / part.info.path)
        shutil.rmtree(part.staging_dir)

    def _roll(self) -> None:
        self._finish_part()
        self._start_part()

    def _write_metadata(self) -> None:
        files = [f for f in self._files]
        counted = [f for f in files if f.message_count]
        start = min((f.start_ns for f in counted), default=0)
        end = max((f.end_ns for f in counted), default=0)
        info = {
            'version': JAZZY_METADATA_VERSION,
            'storage_identifier': self.storage.value,
            'duration': {'nanoseconds': max(0, end - start)},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(f.message_count for f in files),
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': t.name,
                        'type': t.msgtype,
                        'serialization_format': 'cdr',
                        'offered_qos_profiles': qos_metadata_v9(t.qos),
                        'type_description_hash': t.type_hash,
                    },
                    'message_count': t.message_count,
                }
                for t in self._topics.values()
            ],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [f.path for f in files],
            'files': [f.as_metadata() for f in files],
            'custom_data': None,
            'ros_distro': self.ros_distro,
        }
        text = yaml.safe_dump(
            {'rosbag2_bagfile_information': info}, sort_keys=False, default_flow_style=False
        )
        write_text_atomic(self.path / 'metadata.yaml', text)

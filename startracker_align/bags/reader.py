"""Bag reader: a bag directory or one storage file, messages in log-time order across split files,
every failure one :class:`~startracker_align.bags.errors.BagError`."""

from __future__ import annotations

import heapq
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, NamedTuple

import yaml

from startracker_align.bags.enums import STORAGES, Storage
from startracker_align.bags.errors import BagError
from startracker_align.core.errors import one_line

#: PyYAML's safe loader, libyaml's when built with it (the same documents, ~8x faster).
_SAFE_LOADER: Any = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


class BagMessage(NamedTuple):
    """One stored message: topic, type, the exact CDR bytes and the log time (ns)."""

    topic: str
    msgtype: str
    cdr_bytes: bytes
    log_time_ns: int


class BagReader:
    """An open bag (see :func:`open_bag`); use as a context manager or call :meth:`close`.

    Attributes:
        path: the bag directory or storage file.
        storage: ``"mcap"`` or ``"sqlite3"``.
        topics: ``{topic: msgtype}`` of every topic in the bag.
        message_counts: ``{topic: count}`` as the bag's metadata states.
        message_count: total messages.
        start_time_ns: log time of the first message.
        duration_ns: log time of the last message minus that of the first.
        metadata_version: rosbag2 metadata version (``None`` for a bare storage file).
        ros_distro: ``ros_distro`` from the metadata, if any.
        files: storage file names (one, or several for a split bag).
    """

    def __init__(self, path: Path, allow_empty: bool) -> None:
        self.path = path
        self._readers: list[Any] = []
        self.metadata_version: int | None = None
        self.files: list[str] = []
        self.topics: dict[str, str] = {}
        self.message_counts: dict[str, int] = {}
        try:
            self._open(allow_empty)
        except BagError:
            self.close()
            raise
        except FileNotFoundError as exc:
            self.close()
            raise BagError(f'not a rosbag2 bag: {one_line(exc)}') from None
        except OSError as exc:  # permissions, I/O errors: the file itself may be fine
            self.close()
            raise BagError(f'cannot read bag {str(path)!r}: {one_line(exc)}') from None
        except Exception as exc:  # rosbags ReaderError, sqlite3.DatabaseError, struct.error ...
            self.close()
            raise BagError(
                f'cannot read bag {str(path)!r}, truncated or corrupt: {one_line(exc)}'
            ) from None

    def _open(self, allow_empty: bool) -> None:
        """Read the metadata, open the storage, collect topics and counts (raises anything;
        :meth:`__init__` turns it into one :class:`BagError`)."""
        from rosbags.rosbag2 import Reader

        path = self.path
        self._meta = self._read_metadata_file(path) if path.is_dir() else None
        self.storage = self._storage_of(path, self._meta)
        if self._meta is not None:
            self.metadata_version = int(self._meta.get('version', 0)) or None
        main = Reader(path)
        main.open()
        self._readers.append(main)
        self._main = main
        self._collect_topics(main.connections)
        self.message_count: int = int(main.message_count)
        self.start_time_ns: int = int(main.start_time) if self.message_count else 0
        self.duration_ns: int = max(0, int(main.duration) - 1) if self.message_count else 0
        self.ros_distro: str | None = main.ros_distro
        if self._meta is not None:
            self.files = [Path(p).name for p in self._meta.get('relative_file_paths', [])]
        else:
            self.files = [path.name]
        if not allow_empty and self.message_count == 0:
            raise BagError(f'bag {str(path)!r} is empty (no messages)')
        self._file_readers = self._open_file_readers()

    @staticmethod
    def _storage_of(path: Path, meta: dict[str, Any] | None) -> Storage:
        """The storage plugin: the metadata's ``storage_identifier``, else the file suffix."""
        if meta is not None:
            storage = meta.get('storage_identifier')
            if storage not in STORAGES:
                raise BagError(
                    f'unknown storage {storage!r} in {str(path)!r}: expected one of '
                    f"{', '.join(STORAGES)}"
                )
            return Storage(storage)
        by_suffix = {s.suffix: s for s in Storage}
        if path.suffix not in by_suffix:
            raise BagError(
                f'not a rosbag2 bag: {str(path)!r} is neither a bag directory nor a .mcap/.db3 '
                'file'
            )
        return by_suffix[path.suffix]

    def _collect_topics(self, connections: Iterable[Any]) -> None:
        """``topics`` and ``message_counts`` from the storage's connections (one type a topic)."""
        for conn in connections:
            if conn.topic in self.topics and self.topics[conn.topic] != conn.msgtype:
                raise BagError(
                    f'topic {conn.topic} has two types in the bag: '
                    f'{self.topics[conn.topic]} and {conn.msgtype}'
                )
            self.topics[conn.topic] = conn.msgtype
            counts = self.message_counts
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount

    @staticmethod
    def _read_metadata_file(path: Path) -> dict[str, Any]:
        meta_path = path / 'metadata.yaml'
        if not meta_path.is_file():
            raise BagError(f'not a rosbag2 bag: {str(path)!r} has no metadata.yaml')
        try:
            doc = yaml.load(meta_path.read_text(encoding='utf-8'), Loader=_SAFE_LOADER)
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise BagError(f'corrupt bag metadata {str(meta_path)!r}: {one_line(exc)}') from None
        info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
        if not isinstance(info, dict):
            raise BagError(
                f"not a rosbag2 bag: {str(meta_path)!r} lacks 'rosbag2_bagfile_information'"
            )
        return info

    def _open_file_readers(self) -> list[Any]:
        """Per-file readers for a multi-file bag (heap-merged by log time), else ``[]``."""
        from rosbags.rosbag2 import Reader

        if self._meta is None or len(self.files) < 2 or self._main.compression_mode:
            return []
        readers = []
        for name in self.files:
            reader = Reader(self.path / name)
            reader.open()
            self._readers.append(reader)
            readers.append(reader)
        return readers

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> Literal[False]:
        self.close()
        return False

    def close(self) -> None:
        """Close every storage file; idempotent."""
        readers, self._readers = self._readers, []
        for reader in readers:
            try:
                reader.close()
            except Exception:  # closing a half-opened reader must not mask the real error
                pass

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Yield the bag's messages in log-time order (stable for equal times).

        Args:
            topics: restrict to these topics (unknown names are an error); ``None`` = all.

        Raises:
            BagError: unknown topic, or the storage is truncated or corrupt (also detected
                when fewer messages can be read than the metadata promises).
        """
        wanted, expected = self._wanted(topics)
        sources = self._file_readers or [self._main]
        read = 0
        try:
            streams = [
                self._stream(reader, wanted, index) for index, reader in enumerate(sources)
            ]
            # one storage file: its own order is the log-time order (no merge to pay per message)
            merged = streams[0] if len(streams) == 1 else heapq.merge(*streams)
            for _, _, _, msg in merged:
                read += 1
                yield msg
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f'corrupt bag {str(self.path)!r}: {one_line(exc)}') from None
        self._check_count(read, expected)

    def raw_messages(self, topics: Iterable[str] | None = None
                     ) -> Iterator[tuple[str, bytes, int]]:
        """:meth:`messages` as plain ``(topic, cdr_bytes, log_time_ns)`` tuples: the same
        messages in the same order with the same checks and errors, without a
        :class:`BagMessage` each (what ``process`` reads; the type is ``topics[topic]``).

        One storage file (a bare file, a one-file bag, or the files of a compressed bag read
        through one reader): the storage's messages passed straight on, with their count. A
        split bag: :meth:`messages`' merge, unpacked.

        Raises:
            BagError: as :meth:`messages`.
        """
        if self._file_readers:
            for msg in self.messages(topics):
                yield msg.topic, msg.cdr_bytes, msg.log_time_ns
            return
        wanted, expected = self._wanted(topics)
        conns = [c for c in self._main.connections if c.topic in wanted]
        read = 0
        try:
            if conns:  # (rosbags reads every connection when given none)
                # the storage's own bytes and int as they come (rosbags' messages() yields
                # tuple[Connection, int, bytes]; BagMessage's bytes() and int() of them are
                # the same objects; test_lean_paths checks the types)
                for conn, timestamp, data in self._main.messages(connections=conns):
                    read += 1
                    yield conn.topic, data, timestamp
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f'corrupt bag {str(self.path)!r}: {one_line(exc)}') from None
        self._check_count(read, expected)

    def _wanted(self, topics: Iterable[str] | None) -> tuple[set[str], int]:
        """The topics to read (``None`` = all) and how many messages the metadata lists for
        them; :class:`BagError` for a closed bag or an unknown topic."""
        if not self._readers:
            raise BagError(f'bag {str(self.path)!r} is closed')
        wanted = set(self.topics) if topics is None else set(topics)
        if unknown := sorted(wanted - set(self.topics)):
            raise BagError(f"topics not in the bag: {', '.join(unknown)}")
        return wanted, sum(self.message_counts[t] for t in wanted)

    def _check_count(self, read: int, expected: int) -> None:
        """:class:`BagError` when a bag directory gave fewer messages than its metadata lists."""
        if self._meta is not None and read < expected:
            raise BagError(
                f'truncated bag {str(self.path)!r}: read {read} of {expected} messages the '
                'metadata lists'
            )

    @staticmethod
    def _stream(
        reader: Any, wanted: set[str], index: int
    ) -> Iterator[tuple[int, int, int, BagMessage]]:
        conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:
            return
        for seq, (conn, timestamp, data) in enumerate(reader.messages(connections=conns)):
            msg = BagMessage(conn.topic, conn.msgtype, bytes(data), int(timestamp))
            yield (int(timestamp), index, seq, msg)

    def offered_qos(self, topic: str) -> list[Any]:
        """Offered QoS profiles of ``topic`` as ``rosbags.interfaces.Qos`` (may be empty)."""
        if topic not in self.topics:
            raise BagError(f'topic {topic!r} is not in the bag')
        for conn in self._main.connections:
            if conn.topic == topic:
                return list(conn.ext.offered_qos_profiles)
        return []

    def type_hash(self, topic: str) -> str:
        """RIHS01 type hash stored for ``topic`` (``""`` if the bag has none)."""
        if topic not in self.topics:
            raise BagError(f'topic {topic!r} is not in the bag')
        return next((str(c.digest) for c in self._main.connections if c.topic == topic), '')


def open_bag(path: str | os.PathLike[str], *, allow_empty: bool = False) -> BagReader:
    """Open a rosbag2 bag (directory with ``metadata.yaml``, or a bare ``.mcap``/``.db3``).

    Args:
        path: bag directory or storage file.
        allow_empty: accept a bag without messages (default: :class:`BagError`).

    Raises:
        BagError: missing path, not a bag, truncated/corrupt storage, unknown storage, empty
            bag; the message is one line and names the path.
    """
    p = Path(path)
    if not p.exists():
        raise BagError(f'bag not found: {str(p)!r} does not exist')
    return BagReader(p, allow_empty)

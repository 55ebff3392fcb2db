"""Storage plugins and metadata version (rosbag2 Jazzy)."""

from __future__ import annotations

from enum import StrEnum


class Storage(StrEnum):
    """A rosbag2 storage plugin, by its ``storage_identifier``; equal to that string."""

    MCAP = 'mcap'
    SQLITE3 = 'sqlite3'

    @property
    def suffix(self) -> str:
        """File name ending of one storage file (``.mcap``, ``.db3``), as ``ros2 bag record``."""
        return {Storage.MCAP: '.mcap', Storage.SQLITE3: '.db3'}[self]


#: Storage identifiers understood by :class:`~startracker_align.bags.writer.BagWriter` and
#: :func:`~startracker_align.bags.reader.open_bag`.
STORAGES: tuple[str, ...] = tuple(s.value for s in Storage)

#: rosbag2 metadata version written by Jazzy's rosbag2 (0.26.x) and by ``BagWriter``.
JAZZY_METADATA_VERSION: int = 9

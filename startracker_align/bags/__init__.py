"""rosbag2 bag I/O on the ``rosbags`` library: write and read Jazzy bags without DDS.

Modules, one job each (as ``rosbags.rosbag2`` splits its own): :mod:`.enums` (storage plugins),
:mod:`.errors` (:class:`BagError`), :mod:`.serialization` (message types, CDR, decoders),
:mod:`.cdr` (built-in reader of the tracker types), :mod:`.qos`, :mod:`.writer`, :mod:`.reader`,
:mod:`.topics` (tracker discovery). This package re-exports their public names.

What this module guarantees:

* **Exact bytes.** :meth:`BagWriter.write` stores the CDR bytes it is given unchanged (the
  4-byte encapsulation header included, as ``rclpy.serialization.serialize_message`` and a raw
  subscription deliver them); :meth:`BagReader.messages` gives back the same bytes. CDR padding
  bytes are not canonical (Fast-CDR leaves them uninitialised), so two serializers may produce
  different bytes for the same message; only the decoded values are comparable across
  serializers.
* **Jazzy layout.** A bag is a directory ``<bag>/`` holding ``metadata.yaml`` and the storage
  files ``<bag>_0.mcap``, ``<bag>_1.mcap`` … (``.db3`` for sqlite3), the names ``ros2 bag
  record`` uses. ``metadata.yaml`` is rosbag2 metadata version 9, the version Jazzy's rosbag2
  (0.26) writes: ``offered_qos_profiles`` is a YAML *list* of profiles with lower-case policy
  names (``keep_last``, ``reliable`` …); inside each storage file (MCAP channel metadata,
  sqlite3 ``topics`` table) the same list is stored as a YAML *string*, as rosbag2 does.
  ``type_description_hash`` is the RIHS01 hash of the type (identical to the hash in the
  installed ``share/<pkg>/msg/<Type>.json``).
* **Splitting.** ``split_size_bytes`` / ``split_duration_s`` start a new storage file of the
  *same* bag when the next message would exceed the limit, as ``ros2 bag record
  --max-bag-size / --max-bag-duration`` do: one directory, one ``metadata.yaml`` listing every
  file in ``relative_file_paths`` and ``files``. Each file is produced by a
  ``rosbags.rosbag2.Writer`` in a staging directory and moved into the bag on roll-over; the
  combined ``metadata.yaml`` is written by this module (rosbags' Writer knows one file only).
  The size limit counts message payload bytes, not storage overhead.
* **Metadata always written.** :meth:`BagWriter.close` runs on normal exit *and* on
  exceptions (the context manager never aborts), so every message accepted by
  :meth:`BagWriter.write` is in the bag and ``metadata.yaml`` describes it.
* **Reading** (:func:`open_bag`) accepts a bag directory (mcap or sqlite3, detected from
  ``storage_identifier``) or a single ``.mcap`` / ``.db3`` file, yields messages in log-time
  order (heap-merged across split files) and turns every failure (missing path, not a bag,
  truncated or corrupt file, unknown storage, empty bag) into one :class:`BagError` with a
  one-line message.

Decoding: :func:`deserialize` turns CDR bytes into the rclpy message class, either with
``rclpy.serialization`` (``decoder="rclpy"``, the default) or with the pure-Python
``rosbags.typesys`` Jazzy typestore (``decoder="rosbags"``), whose result is converted field by
field into the same rclpy class, so downstream code sees identical objects either way.
:func:`decode_tracker_message` is the offline tools' fast path for the two tracker types
(``QuaternionStamped``, ``PointCloud2``): plain CDR read with ``struct`` into read-only named
tuples with the rclpy attribute names and values (the cloud's ``data`` a memoryview into the
CDR bytes, no copy), and everything it does not take as plain handed to rclpy.
"""


from startracker_align.bags.decoding import (BUILTIN_DECODER_TYPES, DECODERS, CdrHeader,
                                             CdrPointCloud2, CdrPointField, CdrQuaternion,
                                             CdrQuaternionStamped, CdrTime,
                                             decode_tracker_message, message_decoder)
from startracker_align.bags.enums import JAZZY_METADATA_VERSION, STORAGES, Storage
from startracker_align.bags.errors import BagError
from startracker_align.bags.qos import qos_to_rosbags
from startracker_align.bags.reader import BagMessage, BagReader, open_bag
from startracker_align.bags.serialization import (ATTITUDE_MSGTYPE, STARS_MSGTYPE, deserialize,
                                                  jazzy_typestore, message_class, serialize,
                                                  type_description_hash)
from startracker_align.bags.topics import TrackerTopics, discover_trackers
from startracker_align.bags.writer import BagWriter

__all__ = [
    'ATTITUDE_MSGTYPE',
    'BagError',
    'BagMessage',
    'BagReader',
    'BagWriter',
    'BUILTIN_DECODER_TYPES',
    'CdrHeader',
    'CdrPointCloud2',
    'CdrPointField',
    'CdrQuaternion',
    'CdrQuaternionStamped',
    'CdrTime',
    'DECODERS',
    'JAZZY_METADATA_VERSION',
    'STARS_MSGTYPE',
    'STORAGES',
    'Storage',
    'TrackerTopics',
    'decode_tracker_message',
    'deserialize',
    'discover_trackers',
    'jazzy_typestore',
    'message_class',
    'message_decoder',
    'open_bag',
    'qos_to_rosbags',
    'serialize',
    'type_description_hash',
]

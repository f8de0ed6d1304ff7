"""rosbag2-compatible MCAP bags: a writer and a streaming reader.

The format (bags/README.md) is what ``ros2 bag record -s mcap`` writes
on Jazzy: profile ``ros2``, message encoding ``cdr`` (bytes from
``rclpy.serialization``), schema encoding ``ros2msg`` with the full
concatenated definition, channel metadata ``offered_qos_profiles`` (rosbag2
v9 YAML) and ``topic_type_hash`` (RIHS01), log time = publish time = the
capture stamp, zstd chunks, summary and statistics. A bag is either a bare
``.mcap`` file or a rosbag2 directory holding ``metadata.yaml`` and
``<name>_0.mcap``.

The reader parses chunks itself (message payloads are zero-copy views into
the decompressed chunk) and keeps at most the chunks that overlap in time in
memory, so memory does not grow with the bag. It survives damaged files: a
missing or unreadable summary (a truncated bag) falls back to a linear scan
that stops cleanly at the last complete record; a chunk that does not
decompress or parse is skipped. Each such event is logged and counted in
:attr:`BagReader.skipped`; with ``strict=True`` it is a :class:`BagError`
instead. Time is integer nanoseconds everywhere.
"""
from __future__ import annotations

import heapq
import io
import logging
import os
import struct
import zlib
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

import yaml

from dytact_core.errors import BagError

from ..msg.definitions import canonical_cdr, message_class, message_definition, normalize_type_name

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
PROFILE = "ros2"
ROSBAG2_VERSION = 9
ROS_DISTRO = "jazzy"

# Topics whose publishers are latched (late subscribers still get the last message).
LATCHED_SUFFIXES = ("/extrinsics", "/background", "/init_cloud", "/contact/accumulated", "/tf_static", "/config")

# RMW_DURATION_INFINITE as rosbag2 writes it.
_INFINITE = {"sec": 9223372036, "nsec": 854775807}

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_ATTACHMENT, _OP_DATA_END = 0x09, 0x0F
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
_ATTACHMENT_TIMES = struct.Struct("<QQ")


def is_latched(topic: str) -> bool:
    """Whether ``topic`` is published transient_local in the DyTact contract."""
    return topic.endswith(LATCHED_SUFFIXES)


def qos_profile(latched: bool, depth: int | None = None) -> dict[str, Any]:
    """One rosbag2 v9 QoS profile (reliable, keep_last; transient_local when latched)."""
    return {
        "history": "keep_last",
        "depth": depth if depth is not None else (1 if latched else 10),
        "reliability": "reliable",
        "durability": "transient_local" if latched else "volatile",
        "deadline": dict(_INFINITE),
        "lifespan": dict(_INFINITE),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(_INFINITE),
        "avoid_ros_namespace_conventions": False,
    }


def qos_yaml(profiles: list[dict[str, Any]]) -> str:
    """Profiles as the YAML string rosbag2 stores in ``offered_qos_profiles``."""
    return yaml.safe_dump(profiles, default_flow_style=False, sort_keys=False).rstrip("\n")


class TopicInfo(NamedTuple):
    """One topic of a bag."""

    topic: str
    type_name: str
    count: int
    qos: str
    type_hash: str


class BagMessage(NamedTuple):
    """One message as stored: ``data`` is the CDR payload (a read-only buffer)."""

    topic: str
    type_name: str
    log_time_ns: int
    data: memoryview


class DecodedMessage(NamedTuple):
    """One message decoded into its rclpy class."""

    topic: str
    type_name: str
    log_time_ns: int
    msg: Any


def type_name_of(msg: Any) -> str:
    """``pkg/msg/Type`` of an rclpy message instance."""
    cls = type(msg)
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def bag_kind(path: str | Path) -> str:
    """What a bag at `path` is on disk, as :class:`BagWriter` lays it out: "file" for ``.mcap``, else "folder"."""
    return "file" if Path(path).suffix == ".mcap" else "folder"


class BagWriter:
    """Write a rosbag2-compatible MCAP bag.

    Parameters
    ----------
    path : path
        ``something.mcap`` writes a bare file; any other name (or
        ``directory=True``) writes a rosbag2 directory with
        ``metadata.yaml`` and ``<name>_0.mcap``.
    chunk_size : int
        Bytes of messages per chunk before it is compressed and flushed.
    compression : {"zstd", "lz4", "none"}
    directory : bool, optional
        Force the directory layout.

    Use as a context manager; messages can come in any order, but readers
    stream fastest when they come in stamp order.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = 4 << 20,
        compression: str = "zstd",
        directory: bool | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in kinds:
            raise BagError(f"{path}: compression {compression!r} is not one of {sorted(kinds)}")
        if chunk_size <= 0:
            raise BagError(f"{path}: chunk_size {chunk_size} must be positive")
        path = Path(path)
        self.directory = path.suffix != ".mcap" if directory is None else directory
        # Created exclusively (mkdir, open "x"): a writer never writes into another's bag.
        try:
            if self.directory:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.mkdir()
                self.dir_path: Path | None = path
                self.path = path / f"{path.name}_0.mcap"
            else:
                self.dir_path = None
                self.path = path
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self.compression = "" if compression == "none" else compression
            self._file = open(self.path, "xb")
        except FileExistsError:
            raise BagError(f"{path}: bag exists already, not overwriting") from None
        except OSError as exc:
            raise BagError(f"{path}: cannot create the bag ({exc.strerror or exc})") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile=PROFILE, library="dytact")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._topics: dict[str, tuple[str, str, str]] = {}  # topic -> (type, qos yaml, hash)
        self._counts: Counter[str] = Counter()
        self._start = 2**63 - 1
        self._end = 0
        self._serialize = None
        self.closed = False

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_topic(
        self,
        topic: str,
        type_name: str,
        *,
        latched: bool | None = None,
        qos: str | None = None,
        definition: tuple[str, str] | None = None,
    ) -> int:
        """Register ``topic`` (idempotent for the same type) and return its channel id.

        Parameters
        ----------
        topic : str
        type_name : str
            ``pkg/msg/Type``.
        latched : bool, optional
            transient_local QoS; defaults to :func:`is_latched`.
        qos : str, optional
            A verbatim ``offered_qos_profiles`` YAML string (overrides ``latched``).
        definition : (str, str), optional
            ``(ros2msg text, RIHS01 hash)`` for a type not installed here.
        """
        type_name = normalize_type_name(type_name)
        if topic in self._topics:
            if self._topics[topic][0] != type_name:
                raise BagError(
                    f"{self.path}: topic {topic!r} already has type {self._topics[topic][0]!r}, "
                    f"not {type_name!r}"
                )
            return self._channels[topic]
        if definition is None:
            found = message_definition(type_name)
            definition = (found.text, found.type_hash)
        text, digest = definition
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=text.encode("utf-8"))
        if qos is None:
            qos = qos_yaml([qos_profile(is_latched(topic) if latched is None else latched)])
        self._channels[topic] = self._writer.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": qos, "topic_type_hash": digest},
        )
        self._topics[topic] = (type_name, qos, digest)
        return self._channels[topic]

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialize an rclpy message and write it at ``stamp_ns`` (int ns)."""
        if self._serialize is None:
            from rclpy.serialization import serialize_message

            self._serialize = serialize_message
        if topic not in self._topics:
            self.add_topic(topic, type_name_of(msg))
        # rclpy's bytes may be over-long with uninitialized padding (see dytact_nodes.msg.definitions.canonical_cdr).
        self.write_raw(topic, canonical_cdr(msg, self._serialize(msg)), stamp_ns)

    def write_raw(self, topic: str, data: bytes, stamp_ns: int) -> None:
        """Write an already CDR-serialized payload on a registered topic."""
        if self.closed:
            raise BagError(f"{self.path}: bag is closed")
        if topic not in self._channels:
            raise BagError(f"{self.path}: topic {topic!r} was not added before writing raw data")
        stamp_ns = int(stamp_ns)
        if not 0 <= stamp_ns < 2**63:
            raise BagError(f"{self.path}: topic {topic!r} stamp {stamp_ns} ns is outside [0, 2^63)")
        self._writer.add_message(self._channels[topic], log_time=stamp_ns, data=data,
                                 publish_time=stamp_ns, sequence=self._counts[topic])
        self._counts[topic] += 1
        self._start = min(self._start, stamp_ns)
        self._end = max(self._end, stamp_ns)

    def flush(self, fsync: bool = False) -> None:
        """Close the chunk in progress and push it to the file (and the disk with ``fsync``).

        What was flushed stays readable if the process dies before
        :meth:`close`: the reader rebuilds the index by a linear scan.
        """
        if self.closed:
            return
        self._writer.flush()
        if fsync:
            os.fsync(self._file.fileno())

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream",
               log_time_ns: int = 0) -> None:
        """Store a file (e.g. ground truth) as an MCAP attachment."""
        self._writer.add_attachment(create_time=log_time_ns, log_time=log_time_ns, name=name,
                                    media_type=media_type, data=data)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Store a string-to-string metadata record."""
        bad = {k: v for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)}
        if bad:
            raise BagError(f"{self.path}: metadata {name!r} has non-string entries {sorted(map(str, bad))}")
        self._writer.add_metadata(name, data)

    def _bag_information(self) -> dict[str, Any]:
        total = sum(self._counts.values())
        start = self._start if total else 0
        duration = self._end - self._start if total else 0
        return {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": yaml.safe_load(qos),
                        "type_description_hash": digest,
                    },
                    "message_count": self._counts[topic],
                }
                for topic, (type_name, qos, digest) in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{
                "path": self.path.name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": total,
            }],
            "custom_data": None,
            "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        """Write the summary (and ``metadata.yaml`` for a directory); idempotent."""
        if self.closed:
            return
        self.closed = True
        info = self._bag_information()
        self._writer.add_metadata("rosbag2", {
            "serialized_metadata": yaml.safe_dump(info, sort_keys=False),
            "ROS_DISTRO": ROS_DISTRO,
        })
        self._writer.finish()
        self._file.close()
        if self.dir_path is not None:
            text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
            (self.dir_path / "metadata.yaml").write_text(text)


class _Schema(NamedTuple):
    name: str
    encoding: str
    data: bytes


class _Channel(NamedTuple):
    topic: str
    schema_id: int
    message_encoding: str
    metadata: dict[str, str]


class _Index(NamedTuple):
    """Where one chunk is, which times and (when indexed) which channels it holds."""

    start_ns: int
    end_ns: int
    offset: int
    length: int
    channels: frozenset[int]


def _remaining(f: io.BufferedReader) -> int:
    """Bytes left after the current position (a record claiming more is cut short)."""
    return os.fstat(f.fileno()).st_size - f.tell()


def _read_str(buf: memoryview, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise ValueError(f"string of {n} bytes runs past its record")
    return bytes(buf[pos:pos + n]).decode("utf-8"), pos + n


class Attachment(NamedTuple):
    """One attachment record whose CRC matched (or that carries none)."""

    name: str
    media_type: str
    log_time: int
    create_time: int
    data: bytes


def _parse_attachment(body: memoryview) -> Attachment:
    """The fields of an attachment record's body; ValueError if it is malformed or its CRC does not match.

    The record's CRC-32 covers every field before it (times, name, media
    type, data length and data); 0 means none was computed (MCAP spec).
    """
    log_time, create_time = _ATTACHMENT_TIMES.unpack_from(body, 0)
    name, pos = _read_str(body, _ATTACHMENT_TIMES.size)
    media_type, pos = _read_str(body, pos)
    (n,) = _U64.unpack_from(body, pos)
    pos += _U64.size
    if pos + n + _U32.size > len(body):
        raise ValueError(f"attachment {name!r}: data of {n} bytes runs past its record")
    (crc,) = _U32.unpack_from(body, pos + n)
    actual = zlib.crc32(body[:pos + n])
    if crc and actual != crc:
        raise ValueError(f"attachment {name!r}: CRC mismatch (the record says {crc:#010x}, its bytes give "
                         f"{actual:#010x})")
    return Attachment(name, media_type, log_time, create_time, bytes(body[pos:pos + n]))


def _parse_schema(body: memoryview) -> tuple[int, _Schema]:
    (sid,) = _U16.unpack_from(body, 0)
    name, pos = _read_str(body, 2)
    encoding, pos = _read_str(body, pos)
    (n,) = _U32.unpack_from(body, pos)
    return sid, _Schema(name, encoding, bytes(body[pos + 4:pos + 4 + n]))


def _parse_channel(body: memoryview) -> tuple[int, _Channel]:
    cid, schema_id = struct.unpack_from("<HH", body, 0)
    topic, pos = _read_str(body, 4)
    encoding, pos = _read_str(body, pos)
    (n,) = _U32.unpack_from(body, pos)
    pos += 4
    end = pos + n
    metadata = {}
    while pos < end:
        key, pos = _read_str(body, pos)
        value, pos = _read_str(body, pos)
        metadata[key] = value
    return cid, _Channel(topic, schema_id, encoding, metadata)


class BagReader:
    """Read a rosbag2 MCAP bag (bare file or directory), streaming chunk by chunk.

    Parameters
    ----------
    path : path
        A ``.mcap`` file or a rosbag2 directory with ``metadata.yaml``.
    strict : bool
        Raise :class:`BagError` on damage instead of skipping and counting.

    Attributes
    ----------
    skipped : collections.Counter
        Counted skips by reason: ``no_summary`` (read linearly),
        ``truncated``, ``corrupt_chunk``, ``corrupt_attachment``,
        ``unknown_channel``, ``unknown_type``, ``undecodable``.
    corrupt_attachments : list of str
        Names of the attachments the last :meth:`attachment_records` left
        out as damaged ("?" where the name itself is unreadable).

    Examples
    --------
    >>> with BagReader("sample.mcap") as bag:                    # doctest: +SKIP
    ...     for m in bag.decoded(["/hand/right/mano"]):
    ...         print(m.log_time_ns, m.msg.position[:3])
    """

    def __init__(self, path: str | Path, *, strict: bool = False) -> None:
        self.path = Path(path)
        self.strict = strict
        self.skipped: Counter[str] = Counter()
        self.files = self._resolve_files(self.path)
        self._schemas: dict[tuple[int, int], _Schema] = {}
        self._channels: dict[tuple[int, int], _Channel] = {}
        self._indexes: list[list[_Index] | None] = []
        self._counts: Counter[str] = Counter()
        self._counted = True
        self._attachment_offsets: list[list[int]] = []
        self._metadata_offsets: list[list[int]] = []
        self.corrupt_attachments: list[str] = []
        self._handles: list[io.BufferedReader] = []
        self._deserialize = None
        try:
            for i, file in enumerate(self.files):
                try:
                    self._handles.append(open(file, "rb"))
                except OSError as exc:
                    raise BagError(f"{file}: cannot open ({exc.strerror})") from None
                self._open_file(i)
        except BaseException:
            self.close()
            raise

    # -- opening ---------------------------------------------------------

    @staticmethod
    def _resolve_files(path: Path) -> list[Path]:
        if path.is_dir():
            meta = path / "metadata.yaml"
            if not meta.is_file():
                found = sorted(path.glob("*.mcap"))
                if not found:
                    raise BagError(f"{path}: bag directory has neither metadata.yaml nor .mcap files")
                return found
            try:
                info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
                names = info["relative_file_paths"]
            except (yaml.YAMLError, KeyError, TypeError, UnicodeDecodeError) as exc:
                raise BagError(f"{meta}: not rosbag2 metadata ({exc!s:.200})") from None
            except RecursionError:  # PyYAML composes nested collections recursively
                raise BagError(f"{meta}: not rosbag2 metadata (nested too deeply to parse)") from None
            if info.get("storage_identifier", "mcap") != "mcap":
                raise BagError(f"{meta}: storage_identifier {info.get('storage_identifier')!r}, "
                               "only 'mcap' is supported")
            files = [path / n for n in names]
            missing = [str(f) for f in files if not f.is_file()]
            if missing:
                raise BagError(f"{meta}: relative_file_paths lists missing files {missing}")
            return files
        if not path.is_file():
            raise BagError(f"{path}: no such bag file or directory")
        return [path]

    def _skip(self, reason: str, message: str) -> None:
        if self.strict:
            raise BagError(message)
        self.skipped[reason] += 1
        log.warning("%s (skipped)", message)

    def _open_file(self, i: int) -> None:
        f = self._handles[i]
        file = self.files[i]
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise BagError(f"{file}: not an MCAP file (bad magic)")
        profile = self._header_profile(f, file)
        if profile != PROFILE:
            raise BagError(f"{file}: MCAP profile {profile!r}, expected {PROFILE!r}")
        try:
            self._read_summary(i)
        except Exception as exc:  # a damaged summary leaves the linear scan
            self._indexes.append(None)
            self._attachment_offsets.append([])
            self._metadata_offsets.append([])
            self._counted = False
            self._skip("no_summary", f"{file}: summary unreadable ({exc!s:.200}); "
                       "reading linearly up to the last complete record")
            self._scan_definitions(i)

    @staticmethod
    def _header_profile(f: io.BufferedReader, file: Path) -> str:
        """The profile in the header record after the magic; a cut or malformed header is a BagError."""
        size = os.fstat(f.fileno()).st_size
        damaged = f"{file}: damaged or truncated MCAP file ({size} bytes)"
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            raise BagError(f"{damaged}: it ends {len(head)} bytes into the header record, "
                           f"which needs {_RECORD_HEAD.size} for its opcode and length")
        op, n = _RECORD_HEAD.unpack(head)
        if op != _OP_HEADER:
            raise BagError(f"{damaged}: the first record has opcode {op:#x}, not the header's {_OP_HEADER:#x}")
        if n > _remaining(f):
            raise BagError(f"{damaged}: the header record length {n} runs past the end of the file "
                           f"({_remaining(f)} bytes left)")
        try:
            profile, _ = _read_str(memoryview(f.read(n)), 0)
        except (ValueError, struct.error) as exc:
            raise BagError(f"{damaged}: the header record of {n} bytes holds no readable profile "
                           f"({exc!s:.200})") from None
        return profile

    def _read_summary(self, i: int) -> None:
        from mcap.reader import SeekingReader

        f = self._handles[i]
        f.seek(0)
        summary = SeekingReader(f, record_size_limit=os.fstat(f.fileno()).st_size).get_summary()
        if summary is None:
            raise ValueError("the file has no summary section")
        for sid, s in summary.schemas.items():
            self._schemas[(i, sid)] = _Schema(s.name, s.encoding, bytes(s.data))
        for cid, c in summary.channels.items():
            self._channels[(i, cid)] = _Channel(c.topic, c.schema_id, c.message_encoding, dict(c.metadata))
        stats = summary.statistics
        if not summary.chunk_indexes and (stats is None or stats.message_count > 0):
            # Messages outside chunks (an unchunked file) have no index: read them linearly.
            self._indexes.append(None)
        else:
            self._indexes.append(sorted(
                (_Index(c.message_start_time, c.message_end_time, c.chunk_start_offset, c.chunk_length,
                        frozenset(c.message_index_offsets))
                 for c in summary.chunk_indexes), key=lambda c: (c.start_ns, c.offset)))
        if stats is not None:
            for cid, n in stats.channel_message_counts.items():
                if (i, cid) in self._channels:
                    self._counts[self._channels[(i, cid)].topic] += n
        else:
            self._counted = False
        self._attachment_offsets.append([a.offset for a in summary.attachment_indexes])
        self._metadata_offsets.append([m.offset for m in summary.metadata_indexes])

    def _scan_definitions(self, i: int) -> None:
        """Collect schemas and channels from a summary-less file by a linear scan."""
        counted = Counter(self.skipped)
        for _ in self._linear(i, definitions_only=True):
            pass
        # Damage is counted when messages are read, not twice.
        self.skipped = counted

    def close(self) -> None:
        """Close the files; idempotent."""
        for f in self._handles:
            f.close()
        self._handles = []

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- description -----------------------------------------------------

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topic -> :class:`TopicInfo` (counts need a scan when the summary is missing)."""
        if not self._counted:
            counts: Counter[str] = Counter()
            for m in self.messages():
                counts[m.topic] += 1
            self._counts, self._counted = counts, True
        out: dict[str, TopicInfo] = {}
        for (i, _), ch in self._channels.items():
            if ch.topic in out:
                continue
            schema = self._schemas.get((i, ch.schema_id))
            out[ch.topic] = TopicInfo(
                ch.topic, schema.name if schema else "", self._counts[ch.topic],
                ch.metadata.get("offered_qos_profiles", ""), ch.metadata.get("topic_type_hash", ""))
        return out

    def time_range(self) -> tuple[int, int]:
        """``(first, last)`` log time in ns, from the chunk indexes ((0, 0) when empty).

        A file without a readable summary is scanned.
        """
        if any(idx is None for idx in self._indexes):
            first, last = 2**63, -1
            for m in self.messages():
                first, last = min(first, m.log_time_ns), max(last, m.log_time_ns)
            return (first, last) if last >= 0 else (0, 0)
        chunks = [c for idx in self._indexes for c in idx]
        if not chunks:
            return (0, 0)
        return min(c.start_ns for c in chunks), max(c.end_ns for c in chunks)

    # -- messages --------------------------------------------------------

    def _chunk_records(self, i: int, body: memoryview) -> Iterator[tuple[int, int, int, memoryview]]:
        """Decompress one chunk body; yield (log_time, file, channel, data) for its messages."""
        _, _, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
        compression, pos = _read_str(body, _CHUNK_HEAD.size)
        (n,) = _U64.unpack_from(body, pos)
        pos += 8
        if pos + n > len(body):
            raise ValueError(f"chunk data of {n} bytes runs past the record")
        payload = body[pos:pos + n]
        if compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(payload, max_output_size=size)
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(payload)
        elif compression == "":
            data = payload
        else:
            raise ValueError(f"unknown chunk compression {compression!r}")
        if len(data) != size:
            raise ValueError(f"chunk decompressed to {len(data)} bytes, header says {size}")
        if crc and zlib.crc32(data) != crc:
            raise ValueError("chunk CRC mismatch")
        view = memoryview(data)
        records = []
        pos, end = 0, len(view)
        while pos < end:
            op, length = _RECORD_HEAD.unpack_from(view, pos)
            pos += _RECORD_HEAD.size
            if pos + length > end:
                raise ValueError(f"record of {length} bytes runs past the chunk")
            rec = view[pos:pos + length]
            if op == _OP_MESSAGE:
                cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(rec, 0)
                records.append((log_time, cid, rec[_MESSAGE_HEAD.size:]))
            elif op == _OP_SCHEMA:
                sid, schema = _parse_schema(rec)
                self._schemas.setdefault((i, sid), schema)
            elif op == _OP_CHANNEL:
                cid, channel = _parse_channel(rec)
                self._channels.setdefault((i, cid), channel)
            pos += length
        # Chunks may hold messages out of order; a stable sort keeps ties in file order.
        records.sort(key=lambda r: r[0])
        for log_time, cid, payload in records:
            yield log_time, i, cid, payload

    def _load_chunk(self, i: int, idx: _Index) -> list[tuple[int, int, int, memoryview]]:
        f = self._handles[i]
        where = f"{self.files[i]}: chunk at offset {idx.offset}"
        try:
            f.seek(idx.offset)
            raw = f.read(idx.length)
            if len(raw) != idx.length:
                raise ValueError(f"file ends {idx.length - len(raw)} bytes into the chunk")
            op, n = _RECORD_HEAD.unpack_from(raw, 0)
            if op != _OP_CHUNK or n + _RECORD_HEAD.size != idx.length:
                raise ValueError(f"index points at opcode {op:#x} of {n} bytes, not a chunk")
            return list(self._chunk_records(i, memoryview(raw)[_RECORD_HEAD.size:]))
        except Exception as exc:  # any damage inside one chunk costs that chunk only
            self._skip("corrupt_chunk", f"{where} is corrupt ({exc!s:.200})")
            return []

    def _linear(self, i: int, definitions_only: bool = False) -> Iterator[tuple[int, int, int, memoryview]]:
        """Records of file ``i`` in file order, stopping at the first incomplete one."""
        f = self._handles[i]
        f.seek(len(MCAP_MAGIC))
        while True:
            offset = f.tell()
            head = f.read(_RECORD_HEAD.size)
            if not head:
                self._skip("truncated", f"{self.files[i]}: ends at offset {offset} without a footer")
                return
            if len(head) < _RECORD_HEAD.size:
                self._skip("truncated", f"{self.files[i]}: truncated record header at offset {offset}")
                return
            op, n = _RECORD_HEAD.unpack(head)
            if op in (_OP_DATA_END, _OP_FOOTER):
                return
            if definitions_only and op == _OP_MESSAGE:
                f.seek(n, io.SEEK_CUR)
                continue
            body = f.read(n) if n <= _remaining(f) else b""
            if len(body) != n:
                self._skip("truncated", f"{self.files[i]}: record {op:#x} at offset {offset} is cut "
                           f"short ({len(body)} of {n} bytes)")
                return
            view = memoryview(body)
            try:
                if op == _OP_SCHEMA:
                    sid, schema = _parse_schema(view)
                    self._schemas.setdefault((i, sid), schema)
                elif op == _OP_CHANNEL:
                    cid, channel = _parse_channel(view)
                    self._channels.setdefault((i, cid), channel)
                elif op == _OP_MESSAGE:
                    cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(view, 0)
                    yield log_time, i, cid, view[_MESSAGE_HEAD.size:]
                elif op == _OP_CHUNK:
                    records = list(self._chunk_records(i, view))
                    if not definitions_only:
                        yield from records
            except Exception as exc:
                self._skip("corrupt_chunk", f"{self.files[i]}: record {op:#x} at offset {offset} "
                           f"is corrupt ({exc!s:.200})")

    def _indexed(self, i: int, topics: set[str] | None) -> Iterator[tuple[int, int, int, memoryview]]:
        """Messages of file ``i`` in log-time order, holding only chunks that overlap in time."""
        indexes = self._indexes[i]
        assert indexes is not None
        # Heap entries: (time, kind, seq, item); kind 0 (chunk) sorts before 1 (message) at equal
        # times so a chunk starting at t is opened before any message at t is released.
        if topics is not None:
            wanted = {cid for (fi, cid), ch in self._channels.items() if fi == i and ch.topic in topics}
            # A chunk without message indexes may hold anything; one with them lists its channels.
            indexes = [c for c in indexes if not c.channels or c.channels & wanted]
        heap: list[tuple[int, int, int, Any]] = [(c.start_ns, 0, k, c) for k, c in enumerate(indexes)]
        heapq.heapify(heap)
        seq = len(heap)
        while heap:
            t, kind, _, item = heapq.heappop(heap)
            if kind == 0:
                for rec in self._load_chunk(i, item):
                    channel = self._channels.get((i, rec[2]))
                    # Unknown channels go through, so messages() can count them.
                    if topics is None or channel is None or channel.topic in topics:
                        heapq.heappush(heap, (rec[0], 1, seq, rec))
                        seq += 1
            else:
                yield item

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Stored messages, in log-time order per file, files in order.

        Parameters
        ----------
        topics : iterable of str, optional
            Only these topics (all when None).
        """
        wanted = None if topics is None else set([topics] if isinstance(topics, str) else topics)
        if not self._handles and self.files:
            raise BagError(f"{self.path}: reader is closed")
        for i in range(len(self.files)):
            source = self._linear(i) if self._indexes[i] is None else self._indexed(i, wanted)
            for log_time, fi, cid, data in source:
                channel = self._channels.get((fi, cid))
                if channel is None:
                    self._skip("unknown_channel", f"{self.files[fi]}: message on unknown channel {cid}")
                    continue
                if wanted is not None and channel.topic not in wanted:
                    continue
                schema = self._schemas.get((fi, channel.schema_id))
                yield BagMessage(channel.topic, schema.name if schema else "", log_time, data)

    def _class_of(self, message: BagMessage) -> type:
        if not message.type_name:
            raise BagError(f"{self.path}: topic {message.topic!r} has no schema")
        return message_class(message.type_name)

    def _deserialize_as(self, message: BagMessage, cls: type) -> Any:
        if self._deserialize is None:
            from rclpy.serialization import deserialize_message

            self._deserialize = deserialize_message
        try:
            return self._deserialize(bytes(message.data), cls)
        except Exception as exc:  # rclpy raises several types for malformed CDR
            raise BagError(f"{self.path}: topic {message.topic!r} at {message.log_time_ns} ns: "
                           f"payload does not deserialize as {message.type_name} ({exc!s:.200})") from None

    def decode(self, message: BagMessage) -> Any:
        """Deserialize one message into its rclpy class.

        Raises
        ------
        BagError
            The type is unknown here or the payload does not deserialize.
        """
        return self._deserialize_as(message, self._class_of(message))

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[DecodedMessage]:
        """Decoded messages; unknown types (``unknown_type``) and bad payloads
        (``undecodable``) are counted, logged skips, or :class:`BagError` when strict."""
        for m in self.messages(topics):
            try:
                cls = self._class_of(m)
            except BagError as exc:
                self._skip("unknown_type", str(exc))
                continue
            try:
                msg = self._deserialize_as(m, cls)
            except BagError as exc:
                self._skip("undecodable", str(exc))
                continue
            yield DecodedMessage(m.topic, m.type_name, m.log_time_ns, msg)

    # -- attachments and metadata ------------------------------------------

    def _summary_records(self, kind: str) -> Iterator[Any]:
        from mcap.reader import NonSeekingReader, SeekingReader

        for i, f in enumerate(self._handles):
            offsets = (self._attachment_offsets if kind == "attachments" else self._metadata_offsets)[i]
            try:
                if self._indexes[i] is None:
                    f.seek(0)
                    reader = NonSeekingReader(f, record_size_limit=os.fstat(f.fileno()).st_size)
                else:
                    if not offsets:
                        continue
                    f.seek(0)
                    reader = SeekingReader(f, record_size_limit=os.fstat(f.fileno()).st_size)
                yield from (reader.iter_attachments() if kind == "attachments" else reader.iter_metadata())
            except Exception as exc:
                self._skip("truncated", f"{self.files[i]}: {kind} unreadable ({exc!s:.200})")

    def attachment_records(self) -> list[Attachment]:
        """Every attachment whose CRC matches, in file order.

        One that is damaged (a CRC mismatch, a malformed record) is left out
        and counted as ``corrupt_attachment`` in :attr:`skipped`, its name in
        :attr:`corrupt_attachments` (with ``strict``: a BagError). In a file
        without a summary the attachments are found by a linear scan that
        stops, silently, where the file is cut (the message reader counts
        that damage).
        """
        found: list[Attachment] = []
        self.corrupt_attachments = []
        for i in range(len(self._handles)):
            if self._indexes[i] is None:
                records = self._linear_attachments(i)
            else:
                records = (self._record_at(i, offset) for offset in self._attachment_offsets[i])
            for offset, body in records:
                try:
                    found.append(_parse_attachment(memoryview(body)))
                except (ValueError, struct.error, UnicodeDecodeError) as exc:
                    self.corrupt_attachments.append(_attachment_name(body))
                    self._skip("corrupt_attachment", f"{self.files[i]}: attachment at offset {offset} is corrupt "
                               f"({exc!s:.200}); left out")
        return found

    def attachments(self) -> dict[str, bytes]:
        """Attachment name -> data, of every attachment whose CRC matches (see :meth:`attachment_records`)."""
        return {a.name: a.data for a in self.attachment_records()}

    def _record_at(self, i: int, offset: int) -> tuple[int, bytes]:
        """(offset, body) of the attachment record the summary indexes at `offset` (b"" if it is not one)."""
        f = self._handles[i]
        f.seek(offset)
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            return offset, b""
        op, n = _RECORD_HEAD.unpack(head)
        return offset, (f.read(n) if op == _OP_ATTACHMENT and n <= _remaining(f) else b"")

    def _linear_attachments(self, i: int) -> Iterator[tuple[int, bytes]]:
        """(offset, body) of each attachment record of file ``i``, by a linear scan up to the first cut record."""
        f = self._handles[i]
        f.seek(len(MCAP_MAGIC))
        while True:
            offset = f.tell()
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                return
            op, n = _RECORD_HEAD.unpack(head)
            if op in (_OP_DATA_END, _OP_FOOTER) or n > _remaining(f):
                return
            if op == _OP_ATTACHMENT:
                yield offset, f.read(n)
            else:
                f.seek(n, io.SEEK_CUR)

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata record name -> string map."""
        return {m.name: dict(m.metadata) for m in self._summary_records("metadata")}


def _attachment_name(body: bytes) -> str:
    """The name a damaged attachment record gives itself, for the report ("?" when unreadable)."""
    try:
        return _read_str(memoryview(body), _ATTACHMENT_TIMES.size)[0]
    except (ValueError, struct.error, UnicodeDecodeError):
        return "?"


class Recovered(NamedTuple):
    """What :func:`recover_bag` wrote, and the damage it read past."""

    messages: int
    topics: int
    attachments: int
    metadata: int
    skipped: Counter[str]
    left_out: list[str]  # names of the damaged attachments not written


def recover_bag(bag: str | Path, out: str | Path, *, overwrite: bool = False) -> Recovered:
    """Rewrite every readable record of a damaged bag into a complete bag at `out`.

    The job of ``mcap recover``: a bag left without summary or footer (a
    killed recorder), cut short, or with corrupt chunks is read as
    :class:`BagReader` reads it, up to the last complete record and past
    bad chunks, and its messages, topics (type, schema text, QoS, type
    hash), attachments and metadata are written by :class:`BagWriter`
    into a bag that has a summary, so every MCAP reader opens it. The
    messages get fresh sequence numbers; the old ``rosbag2`` metadata
    record is replaced by the writer's own.

    Parameters
    ----------
    bag : path
        The damaged bag (``.mcap`` file or rosbag2 directory).
    out : path
        The recovered bag: ``.mcap`` for a file, any other name for a rosbag2
        directory. Written beside itself and renamed into place when
        complete (:func:`dytact_core.paths.atomic_output`).
    overwrite : bool
        Replace an existing `out`.

    Returns
    -------
    Recovered
        Counts written; ``skipped`` holds the reader's skips by reason, plus
        ``no_schema`` for messages on a channel without a schema (dropped);
        ``left_out`` the attachments whose CRC did not match (not written).

    Raises
    ------
    BagError
        `bag` is not an MCAP bag, or its header is damaged.
    ConfigError
        `out` exists and `overwrite` is false, or it holds `bag`.
    """
    from dytact_core.paths import atomic_output

    bag = Path(bag)
    counts: Counter[str] = Counter()
    with atomic_output(out, overwrite, inputs=[bag], kind=bag_kind(out)) as staged, BagReader(bag) as reader:
        with BagWriter(staged) as writer:
            # Every topic the reader found, messages or not; the first file's definition wins.
            for (i, _), ch in reader._channels.items():
                schema = reader._schemas.get((i, ch.schema_id))
                if schema is not None and ch.topic not in writer._topics:
                    writer.add_topic(ch.topic, schema.name, qos=ch.metadata.get("offered_qos_profiles"),
                                     definition=(schema.data.decode("utf-8", "replace"),
                                                 ch.metadata.get("topic_type_hash", "")))
            messages = 0
            for m in reader.messages():
                if m.topic not in writer._topics:
                    counts["no_schema"] += 1
                    continue
                writer.write_raw(m.topic, bytes(m.data), m.log_time_ns)
                messages += 1
            # Only attachments whose CRC matches: a damaged one is left out (and reported), not written
            # with a fresh CRC of its bad bytes, which would hide the damage for good.
            attachments = 0
            for a in reader.attachment_records():
                writer.attach(a.name, a.data, a.media_type, a.log_time)
                attachments += 1
            metadata = 0
            for record in reader._summary_records("metadata"):
                if record.name != "rosbag2":
                    writer.add_metadata(record.name, dict(record.metadata))
                    metadata += 1
        return Recovered(messages, len(writer._topics), attachments, metadata, reader.skipped + counts,
                         list(reader.corrupt_attachments))

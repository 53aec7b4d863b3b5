"""MCAP bags of the driving graph in the rosbag2 layout, written and read without rclpy.

Layout (what `ros2 bag record -s mcap` writes, rosbag2 metadata version 8):

    <bag>/metadata.yaml      topics, types, type hashes, counts, offered QoS, custom_data
    <bag>/<bag>.mcap         MCAP (profile ros2): one schema per type (ros2msg, the full
                             definition with its dependencies), one channel per topic with
                             metadata `offered_qos_profiles` (rosbag2's YAML), CDR messages
                             stamped with the wall time they arrived (ns since the epoch)

`BagWriter` wraps rosbags' rosbag2 writer and closes an MCAP chunk after every message, so the
file on disk always ends at a message boundary: a recorder killed without a chance to close
(SIGKILL, power loss) leaves every message it wrote, readable with `read_bag`, which falls back
to a tolerant pass over the raw MCAP records (the `mcap` library's StreamReader up to the first
incomplete record, then the complete records of a chunk cut short) when rosbags cannot read a
bag (no metadata.yaml, no summary, a file cut short).
"""
from __future__ import annotations

import io
import struct
import sys
import warnings
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Sequence

from rosbags.interfaces import Qos
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from opted_common.paths import repo_root

INTERFACES = 'opted_interfaces'


class TruncatedBagWarning(UserWarning):
    """The bag ends before its summary: read up to its last complete message."""


def interface_dir() -> Path:
    """The .msg files of opted_interfaces: the installed copy (what the nodes were built from),
    else the source tree."""
    installed = Path(sys.prefix) / 'share' / INTERFACES / 'msg'
    return installed if installed.is_dir() else repo_root() / 'ros2_ws' / 'src' / INTERFACES / 'msg'


@lru_cache(maxsize=1)
def typestore():
    """rosbags' ROS 2 Jazzy typestore plus every opted_interfaces message, from its .msg file."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(interface_dir().glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(), f'{INTERFACES}/msg/{path.stem}'))
    store.register(types)
    return store


class BagWriter:
    """A rosbag2 (version 8, storage mcap) bag being written, one topic per connection.

    `write` takes the message's CDR bytes as they came off the wire (rclpy's serialized
    message, or `rclpy.serialization.serialize_message`): rosbags stores them unchanged."""

    def __init__(self, path: str | Path, custom_data: dict[str, str] | None = None):
        self.path = Path(path)
        self.writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        for key, value in (custom_data or {}).items():
            self.writer.set_custom_data(key, str(value))
        self.connections: dict[str, object] = {}
        self.count = 0
        self.closed = False

    @property
    def mcap_path(self) -> Path:
        return self.path / f'{self.path.name}.mcap'

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> None:
        """msgtype like 'nav_msgs/msg/Odometry'; offered_qos: the publishers' profiles."""
        self.connections[topic] = self.writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=list(offered_qos))

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        self.writer.write(self.connections[topic], int(timestamp_ns), data)
        self.count += 1
        self.flush()

    def flush(self) -> None:
        """Close the pending MCAP chunk and hand it to the OS: the file ends at a message."""
        storage = self.writer.storage
        chunk = getattr(storage, 'chunk', None)
        if chunk is None or not chunk.msgs:        # nothing written since the last flush
            return
        storage.close_chunk()
        storage.bio.flush()

    def set_custom_data(self, key: str, value: str) -> None:
        self.writer.set_custom_data(key, str(value))

    def close(self) -> None:
        """Write the MCAP summary and metadata.yaml (idempotent)."""
        if not self.closed:
            self.closed = True
            self.writer.close()


# ------------------------------------------------------------------------------------ reading
@dataclass
class BagMessage:
    topic: str
    msgtype: str
    log_time_ns: int
    msg: object


@dataclass
class Bag:
    """Every message of a bag, in the order written. `complete`: read with rosbags from its
    summary (False: the tolerant reader recovered what the file holds)."""

    path: Path
    messages: list[BagMessage]
    topics: dict[str, str]
    custom_data: dict[str, str] = field(default_factory=dict)
    complete: bool = True
    warnings: list[str] = field(default_factory=list)

    def of(self, topic: str) -> list[BagMessage]:
        return [m for m in self.messages if m.topic == topic]

    def of_type(self, msgtype: str) -> list[BagMessage]:
        return [m for m in self.messages if m.msgtype == msgtype]


def _mcap_file(path: Path) -> Path:
    if path.is_file():
        return path
    files = sorted(path.glob('*.mcap'))
    if not files:
        raise FileNotFoundError(f'{path}: no .mcap file in the bag folder')
    return files[0]


def read_bag(path: str | Path) -> Bag:
    """A bag folder (or its .mcap file): rosbags' AnyReader, else the tolerant MCAP pass with a
    TruncatedBagWarning naming what was recovered."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    try:
        return _read_rosbags(folder)
    except Exception as exc:                          # noqa: BLE001 - any failure: try harder
        reason = f'{type(exc).__name__}: {exc}'
    bag = _read_tolerant(_mcap_file(path))
    custom = _custom_data_from_yaml(folder / 'metadata.yaml')
    bag.custom_data = {**custom, **bag.custom_data}
    text = (f'{folder}: not readable as a complete bag ({reason}); read {len(bag.messages)} '
            f'messages up to the last complete one')
    bag.warnings.insert(0, text)
    warnings.warn(text, TruncatedBagWarning, stacklevel=2)
    return bag


def _read_rosbags(folder: Path) -> Bag:
    from rosbags.highlevel import AnyReader
    with AnyReader([folder], default_typestore=typestore()) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        messages = [BagMessage(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype))
                    for c, t, raw in reader.messages()]
        custom = dict(getattr(reader.readers[0].storage.metadata, 'custom', None) or {})
    return Bag(folder, messages, topics, custom)


def _custom_data_from_yaml(path: Path) -> dict[str, str]:
    if not path.is_file():
        return {}
    try:
        from ruamel.yaml import YAML
        info = YAML(typ='safe').load(path.read_text())['rosbag2_bagfile_information']
        return dict(info.get('custom_data') or {})
    except Exception:                                 # noqa: BLE001 - metadata is optional here
        return {}


def _read_tolerant(mcap: Path) -> Bag:
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, DataEnd, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    data = mcap.read_bytes()
    stream = io.BytesIO(data)
    records: list = []
    end = 0                                  # offset after the last complete top-level record
    problem = ''
    try:
        reader = StreamReader(stream, emit_chunks=True)
        for record in reader.records:
            if isinstance(record, Chunk):
                records += breakup_chunk(record)
            else:
                records.append(record)
            end = stream.tell()
            if isinstance(record, DataEnd):          # the summary repeats what came before
                break
        else:
            end = len(data)
    except (McapError, struct.error, EOFError, ValueError, UnicodeDecodeError) as exc:
        problem = f'{type(exc).__name__} at byte {end}'
        records += _partial_chunk(data[end:], Message, Channel, Schema)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for schema in schemas.values():
        if schema.encoding == 'ros2msg':
            types.update(get_types_from_msg(schema.data.decode(), schema.name))
    store.register(types)
    messages, skipped = [], 0
    for record in records:
        if not isinstance(record, Message):
            continue
        channel = channels.get(record.channel_id)
        schema = schemas.get(channel.schema_id) if channel else None
        if schema is None:
            skipped += 1
            continue
        try:
            msg = store.deserialize_cdr(record.data, schema.name)
        except Exception:                             # noqa: BLE001 - a damaged message
            skipped += 1
            continue
        messages.append(BagMessage(channel.topic, schema.name, record.log_time, msg))
    custom = {}
    for record in records:
        if isinstance(record, Metadata) and record.name == 'rosbag2':
            custom = _custom_from_serialized(record.metadata.get('serialized_metadata', ''))
    topics = {c.topic: schemas[c.schema_id].name for c in channels.values()
              if c.schema_id in schemas}
    notes = [f'the file ends inside a record ({problem})'] if problem else []
    if skipped:
        notes.append(f'{skipped} messages without a readable schema or payload skipped')
    return Bag(mcap.parent, messages, topics, custom, complete=False, warnings=notes)


def _custom_from_serialized(text: str) -> dict[str, str]:
    try:
        from ruamel.yaml import YAML
        return dict(YAML(typ='safe').load(text).get('custom_data') or {})
    except Exception:                                 # noqa: BLE001
        return {}


def _partial_chunk(tail: bytes, Message, Channel, Schema) -> list:
    """The complete records of an uncompressed MCAP chunk record cut short (tail starts at the
    chunk's opcode); nothing from any other record."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    if len(tail) < 9 or tail[0] != Opcode.CHUNK:
        return []
    body = memoryview(tail)[9:]
    try:
        offset = 28                          # start, end, uncompressed size (u64), crc (u32)
        (name_length,) = struct.unpack_from('<I', body, offset)
        compression = bytes(body[offset + 4:offset + 4 + name_length])
        offset += 4 + name_length + 8        # compression string, records length (u64)
    except struct.error:
        return []
    if compression:                          # a compressed chunk cut short cannot be decoded
        return []
    inner, out, pos = body[offset:], [], 0
    readers = {Opcode.MESSAGE: Message.read, Opcode.CHANNEL: Channel.read,
               Opcode.SCHEMA: Schema.read}
    while pos + 9 <= len(inner):
        opcode, length = struct.unpack_from('<BQ', inner, pos)
        if pos + 9 + length > len(inner):
            break
        stream = ReadDataStream(io.BytesIO(bytes(inner[pos + 9:pos + 9 + length])))
        if opcode == Opcode.MESSAGE:
            out.append(Message.read(stream, length))
        elif opcode in readers:
            out.append(readers[opcode](stream))
        pos += 9 + length
    return out

"""TFRecord files without TensorFlow: the record framing, CRC-32C checked, plain or gzip-compressed.

Every record is

    uint64  length                      little-endian, number of data bytes
    uint32  masked_crc32c(length bytes)
    byte    data[length]
    uint32  masked_crc32c(data)

with `masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 (mod 2^32)` over CRC-32C (Castagnoli).
A file written with TFRecord's GZIP compression option is one gzip stream around that framing; it is
read transparently (recognised by a `.gz` suffix or the gzip magic bytes), and byte offsets in
error messages are then offsets into the decompressed stream. ZLIB-compressed TFRecords (no magic
of their own) are not recognised.
"""
from __future__ import annotations

import gzip
import os
import struct
import zlib
from typing import Iterator

import google_crc32c

from opted_sim.scenes.model import SceneFormatError

_HEADER = 12            # uint64 length + uint32 masked CRC of the length
_FOOTER = 4             # uint32 masked CRC of the data
_MASK_DELTA = 0xa282ead8
_GZIP_MAGIC = b'\x1f\x8b'


class TFRecordError(SceneFormatError):
    """A TFRecord file that is truncated or fails a CRC; the message names file, record, offset."""


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C of `data`."""
    crc = google_crc32c.value(data if isinstance(data, bytes) else bytes(data))
    return ((((crc >> 15) | (crc << 17)) & 0xffffffff) + _MASK_DELTA) & 0xffffffff


def is_tfrecord(head: bytes) -> bool:
    """True if the first 12 bytes of `head` are a valid (uncompressed) TFRecord record header."""
    if len(head) < _HEADER:
        return False
    return struct.unpack('<I', head[8:12])[0] == masked_crc32c(head[:8])


def _open(path: str):
    with open(path, 'rb') as raw:
        magic = raw.read(2)
    if path.endswith('.gz') or magic == _GZIP_MAGIC:
        return gzip.open(path, 'rb'), ' (decompressed)'
    return open(path, 'rb'), ''


def iter_records(path: str | os.PathLike) -> Iterator[tuple[int, bytes]]:
    """Yield (record index, data) for every record of a TFRecord file, checking both CRCs.

    Raises TFRecordError (a SceneFormatError) naming the file, the record index and the byte
    offset of the record for a bad length CRC, a bad data CRC, or a file that ends inside a record
    header or inside the data (or its CRC); OSError if the file cannot be opened.
    """
    path = str(path)
    f, stream = _open(path)
    index = offset = 0

    def fail(message: str, at: int):
        raise TFRecordError(f'{path}: record {index}: {message} (byte offset {at}{stream})')

    with f:
        while True:
            try:
                header = f.read(_HEADER)
                if not header:
                    return
                if len(header) < _HEADER:
                    fail(f'file truncated inside the record header ({len(header)} of {_HEADER} '
                         f'bytes)', offset)
                length, length_crc = struct.unpack('<QI', header)
                if length_crc != masked_crc32c(header[:8]):
                    fail('bad length CRC (not a TFRecord file, or corrupt)', offset)
                data = f.read(length)
                if len(data) < length:
                    fail(f'file truncated inside the data ({len(data)} of {length} bytes)', offset)
                footer = f.read(_FOOTER)
                if len(footer) < _FOOTER:
                    fail(f'file truncated inside the data CRC ({len(footer)} of {_FOOTER} bytes)',
                         offset)
            except (OSError, EOFError, zlib.error) as exc:    # gzip.BadGzipFile is an OSError
                fail(f'read failed{" (corrupt gzip stream)" if stream else ""}: {exc}', offset)
            if struct.unpack('<I', footer)[0] != masked_crc32c(data):
                fail('bad data CRC (corrupt record)', offset)
            yield index, data
            index += 1
            offset += _HEADER + length + _FOOTER

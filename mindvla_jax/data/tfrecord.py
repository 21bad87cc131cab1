"""TFRecord files without TensorFlow: checked reads, atomic writes, and a cached random-access index.

A TFRecord file is a sequence of records, each::

    uint64 length (little endian) | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)

Both checksums are verified on every read, so a record is either returned exactly as written or rejected with
:class:`CorruptRecordError`, which names the file and the byte offset of the record. Readers take an explicit
policy: ``on_corrupt="raise"`` (default) stops at the first bad record; ``on_corrupt="skip"`` drops it, counts
it in a :class:`ReadStats`, and resynchronises at the next position whose header checksum and data checksum
both verify. A shard cut short (a partial last record) is corrupt in the same way. Nothing is read silently wrong.

Random access goes through :class:`RecordIndex`, the byte offset and length of every valid record of a shard.
It is built by one sequential scan and cached beside the shard as ``<shard>.idx`` (an ``.npz``), stamped with
the shard's size and mtime: a shard that changed is re-indexed. If the directory is read-only the index is kept
in memory only. :class:`RecordReader` serves ``reader[i]`` from the index with ``os.pread`` (thread-safe) and
re-verifies both checksums, so a shard corrupted after indexing still raises.
"""

from __future__ import annotations

import dataclasses
import io
import os
import struct
import warnings
from pathlib import Path
from typing import Iterable, Iterator

import crc32c
import numpy as np

_HEADER = 12  # uint64 length + uint32 crc of the length
_FOOTER = 4   # uint32 crc of the data
_MASK_DELTA = 0xA282EAD8
ON_CORRUPT = ("raise", "skip")
INDEX_SUFFIX = ".idx"
_INDEX_VERSION = 1
# A length field larger than this is treated as corrupt even if its checksum happens to match (1 TiB).
_MAX_RECORD = 1 << 40


class CorruptRecordError(IOError):
    """A record failed its length or data checksum, or the file ends inside a record."""

    def __init__(self, path: str | os.PathLike, offset: int, reason: str):
        self.path = str(path)
        self.offset = int(offset)
        self.reason = reason
        super().__init__(f"{self.path}: corrupt TFRecord record at byte offset {self.offset}: {reason}")

    def __reduce__(self):  # picklable with its fields (grain worker processes)
        return type(self), (self.path, self.offset, self.reason)


@dataclasses.dataclass
class ReadStats:
    """What a read under ``on_corrupt="skip"`` dropped: ``corrupt`` holds ``(offset, reason)`` per bad record."""

    records: int = 0
    corrupt: list[tuple[int, str]] = dataclasses.field(default_factory=list)
    skipped_bytes: int = 0

    @property
    def num_corrupt(self) -> int:
        return len(self.corrupt)


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC32C: rotate right by 15 bits and add a constant (so CRCs of CRCs stay useful)."""
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(data: bytes) -> bytes:
    """The framed bytes of one record."""
    length = struct.pack("<Q", len(data))
    return b"".join((length, struct.pack("<I", masked_crc32c(length)), data, struct.pack("<I", masked_crc32c(data))))


def _check_policy(on_corrupt: str) -> None:
    if on_corrupt not in ON_CORRUPT:
        raise ValueError(f"on_corrupt must be one of {ON_CORRUPT}, got {on_corrupt!r}")


class TFRecordWriter:
    """Writes records to ``<path>.tmp`` and renames it to ``path`` on a clean close, so a crashed writer never
    leaves a truncated shard under the real name. ``write`` returns the record's byte offset."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".tmp")
        self._f = open(self._tmp, "wb")
        self._offset = 0
        self.offsets: list[int] = []
        self.lengths: list[int] = []

    def write(self, data: bytes) -> int:
        if self._f is None:
            raise ValueError(f"{self.path}: writer is closed")
        offset = self._offset
        self._f.write(encode_record(bytes(data)))
        self._offset += _HEADER + len(data) + _FOOTER
        self.offsets.append(offset)
        self.lengths.append(len(data))
        return offset

    def close(self) -> None:
        if self._f is None:
            return
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        self._f = None
        os.replace(self._tmp, self.path)
        # The writer knows every offset: save the index now instead of rescanning the shard later.
        RecordIndex.from_lists(self.path, self.offsets, self.lengths).save()

    def abort(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "TFRecordWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_tfrecord(path: str | os.PathLike, records: Iterable[bytes]) -> int:
    """Write all ``records`` to one shard (atomically); returns the number written."""
    with TFRecordWriter(path) as w:
        for r in records:
            w.write(r)
        return len(w.offsets)


def _parse_header(header: bytes, path, offset: int, file_size: int) -> int:
    """Length of the record whose 12-byte header is ``header``; raises on a bad checksum or impossible length."""
    if len(header) < _HEADER:
        raise CorruptRecordError(path, offset, f"truncated header ({len(header)} of {_HEADER} bytes)")
    (length,) = struct.unpack("<Q", header[:8])
    (crc,) = struct.unpack("<I", header[8:12])
    if masked_crc32c(header[:8]) != crc:
        raise CorruptRecordError(path, offset, "length checksum mismatch")
    if length > _MAX_RECORD:
        raise CorruptRecordError(path, offset, f"implausible record length {length}")
    end = offset + _HEADER + length + _FOOTER
    if end > file_size:
        raise CorruptRecordError(path, offset, f"truncated record: needs {end - offset} bytes, "
                                               f"file has {file_size - offset} left")
    return length


def _check_data(data: bytes, footer: bytes, path, offset: int) -> None:
    (crc,) = struct.unpack("<I", footer)
    if masked_crc32c(data) != crc:
        raise CorruptRecordError(path, offset, "data checksum mismatch")


def _scan(f, path, file_size: int, on_corrupt: str, stats: ReadStats) -> Iterator[tuple[int, bytes]]:
    """Yield ``(offset, data)`` of every valid record of an open file, applying the corruption policy."""
    offset = 0
    while offset < file_size:
        try:
            f.seek(offset)
            length = _parse_header(f.read(_HEADER), path, offset, file_size)
            data = f.read(length)
            _check_data(data, f.read(_FOOTER), path, offset)
        except CorruptRecordError as e:
            if on_corrupt == "raise":
                raise
            stats.corrupt.append((offset, e.reason))
            nxt = _resync(f, path, offset + 1, file_size)
            stats.skipped_bytes += nxt - offset
            offset = nxt
            continue
        stats.records += 1
        yield offset, data
        offset += _HEADER + length + _FOOTER


def _resync(f, path, start: int, file_size: int) -> int:
    """First position >= start where a complete record verifies (both checksums), else the file size.

    A damaged length field hides where the next record starts, so the skip policy searches byte by byte; the
    header checksum makes false candidates rare and the data checksum rejects the rest.
    """
    pos = start
    chunk = 1 << 20
    while pos + _HEADER + _FOOTER <= file_size:
        f.seek(pos)
        buf = f.read(chunk + _HEADER)
        for i in range(0, max(0, len(buf) - _HEADER + 1)):
            if i >= chunk:
                break
            cand = pos + i
            if buf[i + 5:i + 8] != b"\0\0\0":  # cheap pre-check: lengths < 2^40 have zero top bytes
                continue
            try:
                length = _parse_header(buf[i:i + _HEADER], path, cand, file_size)
            except CorruptRecordError:
                continue
            f.seek(cand + _HEADER)
            data = f.read(length)
            try:
                _check_data(data, f.read(_FOOTER), path, cand)
            except CorruptRecordError:
                continue
            return cand
        pos += chunk
    return file_size


def read_tfrecord(path: str | os.PathLike, on_corrupt: str = "raise",
                  stats: ReadStats | None = None) -> Iterator[bytes]:
    """Iterate the records of one shard sequentially; see the module docstring for ``on_corrupt``."""
    for _, data in iter_tfrecord(path, on_corrupt, stats):
        yield data


def iter_tfrecord(path: str | os.PathLike, on_corrupt: str = "raise",
                  stats: ReadStats | None = None) -> Iterator[tuple[int, bytes]]:
    """Like :func:`read_tfrecord` but yields ``(byte offset, data)``."""
    _check_policy(on_corrupt)
    stats = stats if stats is not None else ReadStats()
    path = Path(path)
    with open(path, "rb") as f:
        yield from _scan(f, path, os.fstat(f.fileno()).st_size, on_corrupt, stats)


def _stamp(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return int(st.st_size), int(st.st_mtime_ns)


@dataclasses.dataclass
class RecordIndex:
    """Byte offsets and lengths of the valid records of one shard, plus the corrupt records a skip-policy scan
    dropped. ``size`` and ``mtime_ns`` stamp the shard version the index describes."""

    path: Path
    offsets: np.ndarray        # [N] int64
    lengths: np.ndarray        # [N] int64
    size: int
    mtime_ns: int
    corrupt_offsets: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    corrupt_reasons: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.offsets)

    @property
    def index_path(self) -> Path:
        return self.path.with_name(self.path.name + INDEX_SUFFIX)

    @classmethod
    def from_lists(cls, path, offsets, lengths) -> "RecordIndex":
        path = Path(path)
        size, mtime = _stamp(path)
        return cls(path, np.asarray(offsets, np.int64), np.asarray(lengths, np.int64), size, mtime)

    @classmethod
    def build(cls, path: str | os.PathLike, on_corrupt: str = "raise") -> "RecordIndex":
        """Scan the shard once; under ``"skip"`` the dropped records are remembered in the index."""
        path = Path(path)
        stats = ReadStats()
        offsets, lengths = [], []
        size, mtime = _stamp(path)
        with open(path, "rb") as f:
            for off, data in _scan(f, path, size, on_corrupt, stats):
                offsets.append(off)
                lengths.append(len(data))
        return cls(path, np.asarray(offsets, np.int64), np.asarray(lengths, np.int64), size, mtime,
                   np.asarray([o for o, _ in stats.corrupt], np.int64), tuple(r for _, r in stats.corrupt))

    def save(self) -> bool:
        """Write ``<shard>.idx`` atomically; returns False (with a warning) where the directory is read-only."""
        tmp = self.index_path.with_name(self.index_path.name + f".tmp{os.getpid()}")
        buf = io.BytesIO()
        np.savez(buf, version=np.int64(_INDEX_VERSION), offsets=self.offsets, lengths=self.lengths,
                 size=np.int64(self.size), mtime_ns=np.int64(self.mtime_ns), corrupt_offsets=self.corrupt_offsets,
                 corrupt_reasons=np.asarray(self.corrupt_reasons, dtype=str))
        try:
            tmp.write_bytes(buf.getvalue())
            os.replace(tmp, self.index_path)
        except OSError as e:
            warnings.warn(f"{self.index_path}: cannot cache the record index ({e}); keeping it in memory")
            return False
        return True

    @classmethod
    def load_cached(cls, path: str | os.PathLike) -> "RecordIndex | None":
        """The cached index if it exists and matches the shard's current size and mtime, else None."""
        path = Path(path)
        idx = path.with_name(path.name + INDEX_SUFFIX)
        try:
            with np.load(idx, allow_pickle=False) as z:
                if int(z["version"]) != _INDEX_VERSION:
                    return None
                index = cls(path, z["offsets"].astype(np.int64), z["lengths"].astype(np.int64), int(z["size"]),
                            int(z["mtime_ns"]), z["corrupt_offsets"].astype(np.int64),
                            tuple(str(r) for r in z["corrupt_reasons"]))
        except (OSError, KeyError, ValueError):
            return None
        return index if (index.size, index.mtime_ns) == _stamp(path) else None

    def check_policy(self, on_corrupt: str) -> None:
        """An index built under "skip" that dropped records must not be used silently under "raise"."""
        if on_corrupt == "raise" and len(self.corrupt_offsets):
            raise CorruptRecordError(self.path, int(self.corrupt_offsets[0]), self.corrupt_reasons[0])


def load_index(path: str | os.PathLike, on_corrupt: str = "raise") -> RecordIndex:
    """The shard's :class:`RecordIndex`: from the ``.idx`` cache when it is current, else built and cached."""
    _check_policy(on_corrupt)
    index = RecordIndex.load_cached(path)
    if index is None:
        index = RecordIndex.build(path, on_corrupt)
        index.save()
    index.check_policy(on_corrupt)
    return index


class RecordReader:
    """Random access to the records of one shard: ``len(reader)``, ``reader[i] -> bytes``.

    Reads use ``os.pread`` on a lazily opened descriptor, so the reader is thread-safe and picklable (grain
    worker processes reopen the file). Every read re-verifies both checksums.
    """

    def __init__(self, path: str | os.PathLike, on_corrupt: str = "raise", index: RecordIndex | None = None):
        self.path = Path(path)
        self.on_corrupt = on_corrupt
        self.index = index if index is not None else load_index(self.path, on_corrupt)
        self._fd: int | None = None

    def __len__(self) -> int:
        return len(self.index)

    def offset(self, i: int) -> int:
        return int(self.index.offsets[i])

    def _pread(self, n: int, offset: int) -> bytes:
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        return os.pread(self._fd, n, offset)

    def __getitem__(self, i: int) -> bytes:
        n = len(self.index)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: record {i} out of range ({n} records)")
        offset, length = int(self.index.offsets[i]), int(self.index.lengths[i])
        buf = self._pread(_HEADER + length + _FOOTER, offset)
        if len(buf) < _HEADER + length + _FOOTER:
            raise CorruptRecordError(self.path, offset, "truncated record (the shard shrank after indexing)")
        got = _parse_header(buf[:_HEADER], self.path, offset, offset + len(buf))
        if got != length:
            raise CorruptRecordError(self.path, offset, f"length {got} differs from the indexed {length}")
        data = buf[_HEADER:_HEADER + length]
        _check_data(data, buf[_HEADER + length:], self.path, offset)
        return data

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_fd"] = None
        return state

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

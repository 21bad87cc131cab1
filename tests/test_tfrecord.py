import os
import struct

import numpy as np
import pytest

from mindvla_jax.data import tfrecord as tfr


def _records(n=6):
    rng = np.random.default_rng(0)
    return [bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)) for _ in range(n)]


def _write(tmp_path, recs, name="a.tfrecord"):
    p = tmp_path / name
    assert tfr.write_tfrecord(p, recs) == len(recs)
    return p


def _offsets(recs):
    out, off = [], 0
    for r in recs:
        out.append(off)
        off += 16 + len(r)
    return out


def test_masked_crc_known_value():
    # CRC32C("123456789") = 0xE3069283 (the standard check value); masked: rotr 15 + 0xA282EAD8.
    assert tfr.masked_crc32c(b"123456789") == 0xC78AB0E5
    # An empty record: zero length, then the data crc is the bare mask delta (crc32c(b"") = 0), little endian.
    rec = tfr.encode_record(b"")
    assert rec[:8] == b"\0" * 8 and rec[12:] == bytes.fromhex("d8ea82a2") and len(rec) == 16


def test_roundtrip_and_index(tmp_path):
    recs = _records()
    p = _write(tmp_path, recs)
    assert list(tfr.read_tfrecord(p)) == recs
    assert os.path.exists(str(p) + ".idx") and not os.path.exists(str(p) + ".tmp")
    idx = tfr.load_index(p)
    np.testing.assert_array_equal(idx.offsets, _offsets(recs))
    reader = tfr.RecordReader(p)
    assert len(reader) == len(recs)
    assert [reader[i] for i in (3, 0, 5, -1)] == [recs[3], recs[0], recs[5], recs[-1]]
    with pytest.raises(IndexError):
        reader[len(recs)]


def test_index_is_cached_and_invalidated(tmp_path):
    recs = _records()
    p = _write(tmp_path, recs)
    os.remove(str(p) + ".idx")
    idx = tfr.load_index(p)  # built by a scan and cached
    assert tfr.RecordIndex.load_cached(p) is not None
    # Append a record: size and mtime change, so the cache is stale and rebuilt.
    with open(p, "ab") as f:
        f.write(tfr.encode_record(b"extra"))
    os.utime(p, ns=(idx.mtime_ns + 10**9, idx.mtime_ns + 10**9))
    assert tfr.RecordIndex.load_cached(p) is None
    assert len(tfr.load_index(p)) == len(recs) + 1


def _corrupt(p, offset, new: bytes):
    with open(p, "r+b") as f:
        f.seek(offset)
        f.write(new)


@pytest.mark.parametrize("where", ["data", "length", "data_crc"])
def test_flipped_byte_raises_named_error_or_is_skipped(tmp_path, where):
    recs = _records()
    p = _write(tmp_path, recs)
    bad = 2
    off = _offsets(recs)[bad]
    pos = {"data": off + 12, "length": off + 1, "data_crc": off + 12 + len(recs[bad])}[where]
    with open(p, "rb") as f:
        f.seek(pos)
        b = f.read(1)
    _corrupt(p, pos, bytes([b[0] ^ 0x10]))
    with pytest.raises(tfr.CorruptRecordError) as e:
        list(tfr.read_tfrecord(p))
    assert e.value.offset == off and str(p) in str(e.value) and f"offset {off}" in str(e.value)
    reason = {"data": "data checksum", "length": "length checksum", "data_crc": "data checksum"}[where]
    assert reason in str(e.value)
    stats = tfr.ReadStats()
    got = list(tfr.read_tfrecord(p, on_corrupt="skip", stats=stats))
    assert got == recs[:bad] + recs[bad + 1:]
    assert stats.num_corrupt == 1 and stats.corrupt[0][0] == off and stats.records == len(recs) - 1
    # The index cached by the writer is stale (mtime changed): a skip-policy index drops the bad record.
    reader = tfr.RecordReader(p, on_corrupt="skip")
    assert [reader[i] for i in range(len(reader))] == recs[:bad] + recs[bad + 1:]


def test_corruption_after_indexing_is_caught_by_random_access(tmp_path):
    recs = _records()
    p = _write(tmp_path, recs)
    reader = tfr.RecordReader(p)
    off = _offsets(recs)[4]
    _corrupt(p, off + 13, b"\xff\xfe")
    with pytest.raises(tfr.CorruptRecordError, match=f"offset {off}: data checksum"):
        reader[4]
    assert reader[3] == recs[3]


def test_truncated_shard(tmp_path):
    recs = _records()
    p = _write(tmp_path, recs)
    size = os.path.getsize(p)
    with open(p, "r+b") as f:
        f.truncate(size - 3)
    last = _offsets(recs)[-1]
    with pytest.raises(tfr.CorruptRecordError, match=f"offset {last}: truncated record"):
        list(tfr.read_tfrecord(p))
    stats = tfr.ReadStats()
    assert list(tfr.read_tfrecord(p, on_corrupt="skip", stats=stats)) == recs[:-1]
    assert stats.corrupt[0][0] == last
    # The stale index is detected (size changed); a raise-policy index build fails with the same error.
    with pytest.raises(tfr.CorruptRecordError, match="truncated"):
        tfr.load_index(p)
    # A skip-policy index remembers what it dropped, and a later raise-policy load refuses it.
    assert len(tfr.load_index(p, on_corrupt="skip")) == len(recs) - 1
    with pytest.raises(tfr.CorruptRecordError, match=f"offset {last}"):
        tfr.load_index(p, on_corrupt="raise")


def test_truncated_header(tmp_path):
    recs = _records(2)
    p = _write(tmp_path, recs)
    with open(p, "ab") as f:
        f.write(b"\x05\x00\x00")
    with pytest.raises(tfr.CorruptRecordError, match="truncated header"):
        list(tfr.read_tfrecord(p))


def test_wrong_length_with_valid_length_crc(tmp_path):
    # A length field rewritten consistently (its own checksum recomputed) but wrong: the data checksum catches it,
    # and the skip policy resynchronises on the next genuine record.
    recs = [b"a" * 40, b"b" * 50, b"c" * 60]
    p = _write(tmp_path, recs)
    off = _offsets(recs)[1]
    length = struct.pack("<Q", 30)
    _corrupt(p, off, length + struct.pack("<I", tfr.masked_crc32c(length)))
    with pytest.raises(tfr.CorruptRecordError, match=f"offset {off}: data checksum"):
        list(tfr.read_tfrecord(p))
    stats = tfr.ReadStats()
    assert list(tfr.read_tfrecord(p, on_corrupt="skip", stats=stats)) == [recs[0], recs[2]]
    assert stats.corrupt[0][0] == off
    # A length beyond the end of the file is reported as truncation.
    length = struct.pack("<Q", 10_000)
    _corrupt(p, off, length + struct.pack("<I", tfr.masked_crc32c(length)))
    with pytest.raises(tfr.CorruptRecordError, match="truncated record"):
        list(tfr.read_tfrecord(p))


def test_bad_policy(tmp_path):
    p = _write(tmp_path, _records(1))
    with pytest.raises(ValueError, match="on_corrupt"):
        list(tfr.read_tfrecord(p, on_corrupt="ignore"))


def test_writer_failure_leaves_no_shard(tmp_path):
    p = tmp_path / "x.tfrecord"
    with pytest.raises(RuntimeError):
        with tfr.TFRecordWriter(p) as w:
            w.write(b"one")
            raise RuntimeError("boom")
    assert not p.exists() and not list(tmp_path.iterdir())


def test_unwritable_index_is_kept_in_memory(tmp_path, monkeypatch):
    recs = _records(3)
    p = _write(tmp_path, recs)
    os.remove(str(p) + ".idx")

    def refuse(self, data):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(type(p), "write_bytes", refuse)
    with pytest.warns(UserWarning, match="cannot cache the record index"):
        reader = tfr.RecordReader(p)
    assert reader[2] == recs[2] and not os.path.exists(str(p) + ".idx")

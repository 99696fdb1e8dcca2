"""Locations and the single-pass hashing reader (no object store needed)."""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fedrc_edge.files import storage
from fedrc_edge.vehicle_logs.fleet import ReadOptions, compute_file_stats


def test_locations_as_users_type_them(tmp_path: Path) -> None:
    assert storage.location("s3://b/city/") == "s3://b/city/"
    assert storage.location("file:///tmp/x%20y.mcap") == Path("/tmp/x y.mcap")
    assert storage.location("logs/city-a") == Path("logs/city-a")
    assert storage.location("C:logs") == Path("C:logs")  # no "://": a path
    assert storage.join("s3://b/city/", "veh", "d.mcap") == "s3://b/city/veh/d.mcap"
    assert storage.name("s3://b/city/veh/") == "veh"
    assert storage.parent("s3://b/city/veh/d.mcap") == "s3://b/city/veh"
    assert storage.canonical("s3://b/city/") == "s3://b/city"
    assert not storage.is_url("file:///tmp/x") and storage.is_url("gs://b/x")


@settings(max_examples=60, deadline=None)
@given(data=st.binary(min_size=0, max_size=3000),
       ops=st.lists(st.tuples(st.integers(0, 3100), st.integers(0, 700)), max_size=12))
def test_digesting_reader_hashes_every_byte_once_whatever_the_reads(
        data: bytes, ops: list[tuple[int, int]]) -> None:
    """Reads in order, skips ahead, seeks back: finish() completes the hash of the whole
    file, equal to hashlib over the bytes."""
    digest = hashlib.sha256()
    reader = storage.DigestingReader(io.BytesIO(data), digest, len(data))
    for offset, n in ops:
        reader.seek(offset)
        assert reader.read(n) == data[offset: offset + n]
    reader.finish()
    assert digest.hexdigest() == hashlib.sha256(data).hexdigest()


def test_statistics_pass_hashes_the_log_it_decodes(example_logs: Path) -> None:
    log = example_logs / "city-a" / "veh-a1" / "drive-01.mcap"
    fs = compute_file_stats(log, ReadOptions())
    assert fs.sha256 == hashlib.sha256(log.read_bytes()).hexdigest()
    assert fs.bytes == os.path.getsize(log)


def test_bounded_json_keeps_int64_numbers_and_the_nesting_limit() -> None:
    """Every JSON document a file gives us: integers under 10**19 in magnitude pass,
    wider ones anywhere in the tree (top level, in a list, as a value, deep) are refused,
    as are infinities, NaN and nesting past the limit; the rest parses as json does."""
    from fedrc_edge.files.bounded_json import JsonLimitError, loads

    big, top = 10**19, 10**19 - 1
    good = [str(top), str(-top), f'[0, {{"a": [{top}, -{top}]}}]', "[" * 64 + "]" * 64,
            '{"a": true, "b": [false, null, 1.5e300, -0.0], "c": "10000000000000000000"}']
    for text in good:
        assert loads(text) == json.loads(text), text
    bad = [str(big), str(-big), f"[1, {big}]", f'{{"a": {{"b": [{-big}]}}}}',
           "[" * 65 + "]" * 65, "[" * 5000 + "]" * 5000, "1e999", "-Infinity", "NaN",
           "[" + "9" * 5000 + "]"]
    for text in bad:
        with pytest.raises(JsonLimitError):
            loads(text)
    with pytest.raises(ValueError):
        loads('{"a": 1')

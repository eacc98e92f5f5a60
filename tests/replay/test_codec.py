"""The blob format and the blob store: exact levels, bounded error, torn and forged blobs refused, atomic files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from durable import TMP_PREFIX
from replay import codec
from replay.blobs import BlobStore, blob_key
from replay.errors import BlobError


def test_quantisation_keeps_key_levels_exact_and_error_small() -> None:
    rng = np.random.default_rng(0)
    state = rng.random((6, 64, 64), dtype=np.float32)
    state[0, :4] = 0.5
    state[1, :4] = 0.0
    state[2, :4] = 1.0
    trajectory = rng.normal(size=(7, 3)).astype(np.float32)
    out = codec.decode(codec.encode_sample(state, state, trajectory))
    assert set(out) == {"x_past", "x_full", "trajectory"}
    assert np.all(out["x_past"][0, :4] == 0.5) and np.all(out["x_past"][1, :4] == 0.0)
    assert np.all(out["x_past"][2, :4] == 1.0)
    assert np.abs(out["x_full"] - state).max() <= 0.5 / codec.QUANT_LEVELS + 1e-7
    np.testing.assert_array_equal(out["trajectory"], trajectory)  # float32 stays exact
    assert codec.encode_sample(state, state, trajectory) == codec.encode_sample(state, state, trajectory)


def test_compact_encoding_of_a_typical_sample() -> None:
    state = np.zeros((6, 256, 256), dtype=np.float32)
    state[0] = 0.5
    state[0, :, 120:136] = 0.95
    state[2, 128:] = 1.0
    blob = codec.encode_sample(state, state, np.zeros((40, 3), np.float32))
    assert len(blob) < 2 * state.nbytes / 100  # two float32 states are 3 MiB


def test_torn_and_forged_blobs_are_refused() -> None:
    blob = codec.encode_x_star(np.full((6, 64, 64), 0.25, np.float32))
    with pytest.raises(BlobError, match="torn"):
        codec.decode(blob[:-10])
    with pytest.raises(BlobError, match="magic"):
        codec.decode(b"XXXX" + blob[4:])
    forged = bytearray(blob)
    forged[8:16] = (2**40).to_bytes(8, "little")  # a header promising a terabyte must not allocate it
    with pytest.raises(BlobError):
        codec.decode(bytes(forged))


def test_blob_store_is_content_addressed_and_checks_hashes(tmp_path: Path) -> None:
    store = BlobStore(tmp_path / "blobs")
    first = store.put(b"hello")
    again = store.put(b"hello")
    assert first.key == blob_key(b"hello") and first.written and not again.written
    assert store.read(first.key) == b"hello"
    many = store.put_many([b"a", b"b", b"c", b"a"])
    assert [m.key for m in many] == [blob_key(x) for x in (b"a", b"b", b"c", b"a")]
    store.path(first.key).write_bytes(b"HELLO")
    with pytest.raises(BlobError, match="corrupt"):
        store.read(first.key)
    with pytest.raises(BlobError, match="malformed"):
        store.path("../../etc/passwd")
    (store.path(many[0].key).parent / f"{TMP_PREFIX}leftover").write_bytes(b"half")
    report = store.sweep_orphans({many[0].key, many[1].key}, tmp_grace_s=0.0)
    assert (report.orphans_removed, report.temp_files_removed, report.blobs_kept) == (2, 1, 2)
    assert sorted(store.keys()) == sorted([many[0].key, many[1].key])

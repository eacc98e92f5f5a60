"""What every ``ObjectStore`` backend promises, run on a local folder and on a real SeaweedFS bucket."""

from __future__ import annotations

import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import pytest

from durable import TMP_PREFIX
from storage import (
    InvalidKeyError,
    LocalStore,
    ObjectCorrupt,
    ObjectExists,
    ObjectNotFound,
    ObjectStore,
    StorageConfigError,
    StorageError,
    open_store,
    sha256_hex,
)
from storage.s3 import S3Store, boto_client
from storage.seaweedfs import SeaweedServer

MiB = 1024 * 1024


def test_roundtrip(object_store: ObjectStore, tmp_path: Path) -> None:
    data = b"sample bytes " * 5000
    object_store.put("blobs/ab/one", data)
    assert object_store.get("blobs/ab/one", sha256=sha256_hex(data)) == data
    assert object_store.exists("blobs/ab/one")
    info = object_store.stat("blobs/ab/one")
    assert info is not None and info.size == len(data) and abs(info.modified - time.time()) < 300
    assert object_store.child("blobs").get("ab/one") == data
    assert object_store.download("blobs/ab/one", tmp_path / "copy", sha256=sha256_hex(data)) == len(data)
    assert (tmp_path / "copy").read_bytes() == data
    object_store.put("blobs/ab/one", b"replaced")  # a plain put replaces
    assert object_store.get("blobs/ab/one") == b"replaced"


def test_sha256_mismatch_is_detected(object_store: ObjectStore, tmp_path: Path) -> None:
    good = b"the bytes the key names"
    key = sha256_hex(good)
    object_store.put(key, good[:-1] + b"!")  # bit rot, or a writer that lied
    with pytest.raises(ObjectCorrupt):
        object_store.get(key, sha256=key)
    with pytest.raises(ObjectCorrupt):
        object_store.download(key, tmp_path / "out", sha256=key)
    assert not (tmp_path / "out").exists()  # nothing half-written left behind under the destination


def test_missing_key(object_store: ObjectStore, tmp_path: Path) -> None:
    with pytest.raises(ObjectNotFound):
        object_store.get("nothing/here")
    with pytest.raises(ObjectNotFound):
        object_store.download("nothing/here", tmp_path / "out")
    assert not object_store.exists("nothing/here")
    assert object_store.stat("nothing/here") is None
    object_store.delete("nothing/here")  # idempotent
    assert list(object_store.list("nothing")) == []


@pytest.mark.parametrize("key", ["", "/abs", "a/../b", "a//b", "./a", f"a/{TMP_PREFIX}x", "a\\b"])
def test_keys_that_could_escape_are_refused(object_store: ObjectStore, key: str) -> None:
    with pytest.raises(InvalidKeyError):
        object_store.put(key, b"x")


def test_create_only_never_replaces(object_store: ObjectStore) -> None:
    object_store.put("uploads/u1", b"first", create_only=True)
    with pytest.raises(ObjectExists):
        object_store.put("uploads/u1", b"second", create_only=True)
    assert object_store.put_many([("uploads/u1", b"third"), ("uploads/u2", b"new")], create_only=True) == [
        False,
        True,
    ]
    with pytest.raises(ObjectExists):
        object_store.put_stream("uploads/u1", iter([b"fourth"]), create_only=True)
    assert object_store.get("uploads/u1") == b"first"
    assert object_store.get("uploads/u2") == b"new"


def _chunks(total: int, size: int = MiB) -> Iterator[bytes]:
    for i in range(total // size):
        yield bytes([i % 251]) * size


def test_stream_larger_than_parts_is_never_held_whole(object_store: ObjectStore) -> None:
    total = 40 * MiB  # eight 5 MiB parts on S3
    expected = sha256_hex(b"".join(_chunks(total)))
    tracemalloc.start()
    try:
        result = object_store.put_stream("big/stream", _chunks(total), expected_sha256=expected)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert (result.size, result.sha256) == (total, expected)
    # Two parts in flight on S3 plus the one being read: well below the stream, which is never held whole.
    assert peak < 0.65 * total, f"peak {peak / MiB:.1f} MiB for a {total // MiB} MiB stream"
    assert object_store.get("big/stream", sha256=expected) == b"".join(_chunks(total))


def test_stream_with_the_wrong_hash_never_appears(object_store: ObjectStore) -> None:
    with pytest.raises(ObjectCorrupt):
        object_store.put_stream("big/wrong", _chunks(6 * MiB), expected_sha256="0" * 64)
    assert not object_store.exists("big/wrong")
    assert object_store.abort_stale_writes(older_than_s=0) == 0  # the failed write cleaned up after itself


def test_list_and_delete(object_store: ObjectStore) -> None:
    for key in ("a/1", "a/2", "a/b/3", "ab/4"):
        object_store.put(key, key.encode())
    assert sorted(i.key for i in object_store.list("a")) == ["a/1", "a/2", "a/b/3"]
    assert sorted(i.key for i in object_store.list("a/")) == ["a/1", "a/2", "a/b/3"]
    assert sorted((i.key, i.size) for i in object_store.list()) == [("a/1", 3), ("a/2", 3), ("a/b/3", 5), ("ab/4", 4)]
    assert sorted(i.key for i in object_store.child("a").list()) == ["1", "2", "b/3"]
    object_store.delete_many(["a/1", "a/b/3", "never/was"])
    assert sorted(i.key for i in object_store.list()) == ["a/2", "ab/4"]


def _leave_a_crashed_write(store: ObjectStore, seaweedfs: SeaweedServer | None) -> None:
    """What a writer killed mid-object leaves: a temporary file, or an incomplete multipart upload."""
    if isinstance(store, LocalStore):
        (store.root / "up").mkdir(parents=True, exist_ok=True)
        (store.root / "up" / f"{TMP_PREFIX}half").write_bytes(b"half an object")
        return
    assert isinstance(store, S3Store) and seaweedfs is not None
    client = boto_client(**seaweedfs.connection())
    upload = client.create_multipart_upload(Bucket=store.bucket, Key=f"{store.prefix}/up/half")
    client.upload_part(Bucket=store.bucket, Key=upload["Key"], UploadId=upload["UploadId"], PartNumber=1, Body=b"x")


def test_sweep_removes_crashed_writes_and_orphans(object_store: ObjectStore, request: pytest.FixtureRequest) -> None:
    seaweedfs = request.getfixturevalue("seaweedfs") if isinstance(object_store, S3Store) else None
    _leave_a_crashed_write(object_store, seaweedfs)
    object_store.put("up/kept", b"named by the index")
    object_store.put("up/orphan", b"named by nothing")
    assert sorted(i.key for i in object_store.list()) == ["up/kept", "up/orphan"]  # the debris is never listed
    assert object_store.abort_stale_writes("up", older_than_s=3600) == 0  # a young write may still be running
    assert object_store.abort_stale_writes("up", older_than_s=0) == 1
    assert object_store.abort_stale_writes(older_than_s=0) == 0
    known = {"up/kept"}
    object_store.delete_many(i.key for i in object_store.list() if i.key not in known)
    assert [i.key for i in object_store.list()] == ["up/kept"]


def test_s3_refuses_a_wrong_secret(seaweedfs: SeaweedServer, s3_url: str, tmp_path: Path) -> None:
    store = open_store(s3_url, local_root=tmp_path, **{**seaweedfs.connection(), "secret_access_key": "not-the-secret"})
    with pytest.raises(StorageError):
        store.put("x", b"x")


@pytest.mark.parametrize("url", ["s3://", "ftp://host/x"])
def test_unusable_urls_are_refused(url: str, tmp_path: Path) -> None:
    with pytest.raises(StorageConfigError):
        open_store(url, local_root=tmp_path)


def test_empty_url_is_the_local_folder(tmp_path: Path) -> None:
    store = open_store("", local_root=tmp_path / "var")
    assert isinstance(store, LocalStore) and store.root == tmp_path / "var"

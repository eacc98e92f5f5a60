"""``S3Store``: objects in an S3-compatible bucket (AWS, SeaweedFS, MinIO, Ceph...), below an optional prefix.

Two clients, each where it is the better one (``benchmarks/bench_storage_client.py``, against SeaweedFS on the
development machine: obstore 2.6-3.8x boto3 on small puts, 2.0-5.7x on gets, 1.3x on a multipart upload):

- obstore (Rust, its own connection pool, releases the GIL) for every object operation on the hot path: ``put``
  (``If-None-Match: *`` for ``create_only``), ``put_many``, ``get``, ``download``, ``stat``, ``list``, deletes.
  boto3 spends milliseconds of Python per request, and replay inserts and reads are hundreds of small objects;
- boto3 for what obstore does not offer: a multipart upload whose sha256 is checked before it completes and whose
  completion is conditional (``put_stream``), and listing and aborting the incomplete multipart uploads a killed
  writer leaves (``abort_stale_writes``). Both run once per large object, where bandwidth, not overhead, counts.

An object appears whole or not at all: a PUT and a completed multipart upload are atomic per object in S3.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import obstore
from obstore.exceptions import AlreadyExistsError, BaseError, NotFoundError, PreconditionError
from obstore.store import S3Store as _ObStore

from durable import atomic_output
from storage.base import ObjectInfo, ObjectStore, PutResult, Source
from storage.errors import ObjectCorrupt, ObjectExists, ObjectNotFound, StorageConfigError, StorageError
from storage.keys import check_key, check_prefix, join
from storage.streams import copy_hashing, iter_parts

if TYPE_CHECKING:
    from obstore.store import ClientConfig

_THREADS = 16  # requests in flight for put_many: round trips, not CPU, bound them
_PARTS_IN_FLIGHT = 2  # put_stream holds at most this many parts (and the one it is reading) in memory
_DELETE_BATCH = 1000  # S3 DeleteObjects' limit


class S3Store:
    """Objects in ``bucket`` below ``prefix``; see the module docstring."""

    def __init__(
        self,
        *,
        bucket: str,
        prefix: str = "",
        endpoint_url: str | None = None,
        access_key_id: str | None = None,
        secret_access_key: str | None = None,
        region: str | None = None,
        part_size: int = 8 * 1024 * 1024,
    ) -> None:
        if part_size < 5 * 1024 * 1024:
            raise StorageConfigError(f"part_size must be at least 5 MiB (S3's minimum), got {part_size}")
        self.bucket = bucket
        self.prefix = check_prefix(prefix.strip("/"))
        self.endpoint_url = endpoint_url
        self.region = region or "us-east-1"
        self.part_size = part_size
        self._access_key_id = access_key_id
        self._secret_access_key = secret_access_key
        self._ob = obstore_client(bucket, self.prefix, endpoint_url, access_key_id, secret_access_key, self.region)

    @property
    def url(self) -> str:
        return f"s3://{self.bucket}/{self.prefix}" if self.prefix else f"s3://{self.bucket}"

    def child(self, prefix: str) -> S3Store:
        return S3Store(
            bucket=self.bucket,
            prefix=join(self.prefix, check_key(prefix.strip("/"))),
            endpoint_url=self.endpoint_url,
            access_key_id=self._access_key_id,
            secret_access_key=self._secret_access_key,
            region=self.region,
            part_size=self.part_size,
        )

    @cached_property
    def _boto(self) -> Any:
        return boto_client(
            self.endpoint_url,
            self._access_key_id,
            self._secret_access_key,
            self.region,
            connections=_PARTS_IN_FLIGHT * 2,
        )

    def _full(self, key: str) -> str:
        return join(self.prefix, check_key(key))

    def _error(self, what: str, exc: Exception) -> StorageError:
        return StorageError(f"cannot {what} in {self.url}: {str(exc).splitlines()[0][:300]}")

    # ---- writing -----------------------------------------------------------------------------------------
    def put(self, key: str, data: bytes, *, create_only: bool = False) -> None:
        if not self._put(key, data, create_only):
            raise ObjectExists(f"object {key} already exists in {self.url}")

    def _put(self, key: str, data: bytes, create_only: bool) -> bool:
        check_key(key)
        try:
            obstore.put(self._ob, key, data, mode="create" if create_only else "overwrite", use_multipart=False)
        except (AlreadyExistsError, PreconditionError):
            return False
        except BaseError as exc:
            raise self._error(f"write object {key}", exc) from exc
        return True

    def put_many(self, items: Sequence[tuple[str, bytes]], *, create_only: bool = False) -> list[bool]:
        if len(items) <= 1:
            return [self._put(k, d, create_only) for k, d in items]
        with ThreadPoolExecutor(max_workers=min(_THREADS, len(items))) as pool:
            return list(pool.map(lambda item: self._put(item[0], item[1], create_only), items))

    def put_stream(
        self, key: str, source: Source, *, create_only: bool = False, expected_sha256: str | None = None
    ) -> PutResult:
        full = self._full(key)
        digest = hashlib.sha256()
        size = 0
        try:
            upload_id = self._boto.create_multipart_upload(Bucket=self.bucket, Key=full)["UploadId"]
        except Exception as exc:
            raise self._error(f"start an upload of {key}", exc) from exc
        try:
            parts: list[Future[dict[str, Any]]] = []
            with ThreadPoolExecutor(max_workers=_PARTS_IN_FLIGHT) as pool:
                for number, part in enumerate(iter_parts(source, self.part_size), start=1):
                    digest.update(part)
                    size += len(part)
                    parts.append(pool.submit(self._upload_part, full, upload_id, number, part))
                    while sum(not f.done() for f in parts) >= _PARTS_IN_FLIGHT:
                        next(f for f in parts if not f.done()).result()  # back-pressure: bounded memory
                if not parts:  # an empty stream: S3 needs at least one (possibly empty) part
                    parts.append(pool.submit(self._upload_part, full, upload_id, 1, b""))
                done = [f.result() for f in parts]
            if expected_sha256 is not None and digest.hexdigest() != expected_sha256:
                raise ObjectCorrupt(f"stream for {key} does not hash to {expected_sha256[:12]}")
            extra = {"IfNoneMatch": "*"} if create_only else {}
            self._boto.complete_multipart_upload(
                Bucket=self.bucket, Key=full, UploadId=upload_id, MultipartUpload={"Parts": done}, **extra
            )
        except BaseException as exc:
            self._abort(full, upload_id)
            if _code(exc) == "PreconditionFailed":
                raise ObjectExists(f"object {key} already exists in {self.url}") from exc
            if isinstance(exc, StorageError) or not isinstance(exc, Exception):
                raise
            raise self._error(f"upload {key}", exc) from exc
        return PutResult(key, size, digest.hexdigest())

    def _upload_part(self, full: str, upload_id: str, number: int, data: bytes) -> dict[str, Any]:
        r = self._boto.upload_part(Bucket=self.bucket, Key=full, UploadId=upload_id, PartNumber=number, Body=data)
        return {"PartNumber": number, "ETag": r["ETag"]}

    def _abort(self, full: str, upload_id: str) -> None:
        try:
            self._boto.abort_multipart_upload(Bucket=self.bucket, Key=full, UploadId=upload_id)
        except Exception:  # best effort: abort_stale_writes (or a lifecycle rule) removes it later
            pass

    # ---- reading -----------------------------------------------------------------------------------------
    def get(self, key: str, *, sha256: str | None = None) -> bytes:
        check_key(key)
        try:
            data = bytes(obstore.get(self._ob, key).bytes())
        except (NotFoundError, FileNotFoundError) as exc:
            raise ObjectNotFound(f"object {key} is missing from {self.url}") from exc
        except BaseError as exc:
            raise self._error(f"read object {key}", exc) from exc
        if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
            raise ObjectCorrupt(f"object {key} in {self.url} is corrupt (sha256 mismatch)")
        return data

    def download(self, key: str, dest: Path, *, sha256: str | None = None) -> int:
        check_key(key)
        try:
            result = obstore.get(self._ob, key)
            with atomic_output(dest) as out:
                size, copied = copy_hashing(result.stream(min_chunk_size=1 << 20), out)
                if sha256 is not None and copied != sha256:
                    raise ObjectCorrupt(f"object {key} in {self.url} is corrupt (sha256 mismatch)")
        except (NotFoundError, FileNotFoundError) as exc:
            raise ObjectNotFound(f"object {key} is missing from {self.url}") from exc
        except BaseError as exc:
            raise self._error(f"read object {key}", exc) from exc
        except OSError as exc:
            raise StorageError(f"cannot write {dest}: {exc.strerror or exc}") from exc
        return size

    def exists(self, key: str) -> bool:
        return self.stat(key) is not None

    def stat(self, key: str) -> ObjectInfo | None:
        check_key(key)
        try:
            meta = obstore.head(self._ob, key)
        except (NotFoundError, FileNotFoundError):
            return None
        except BaseError as exc:
            raise self._error(f"look up object {key}", exc) from exc
        return ObjectInfo(key, int(meta["size"]), meta["last_modified"].timestamp())

    # ---- housekeeping ------------------------------------------------------------------------------------
    def delete(self, key: str) -> None:
        self.delete_many([key])

    def delete_many(self, keys: Iterable[str]) -> None:
        batch: list[str] = []
        for key in keys:
            batch.append(check_key(key))
            if len(batch) == _DELETE_BATCH:
                self._delete(batch)
                batch = []
        if batch:
            self._delete(batch)

    def _delete(self, keys: list[str]) -> None:
        try:
            obstore.delete(self._ob, keys)
        except (NotFoundError, FileNotFoundError):
            pass  # S3 deletes are idempotent; a store that says "not found" means the same
        except BaseError as exc:
            raise self._error(f"delete {len(keys)} objects", exc) from exc

    def list(self, prefix: str = "") -> Iterator[ObjectInfo]:
        folder = check_prefix(prefix).strip("/")
        try:
            for chunk in obstore.list(self._ob, folder or None, chunk_size=1000):
                for meta in chunk:
                    yield ObjectInfo(meta["path"], int(meta["size"]), meta["last_modified"].timestamp())
        except BaseError as exc:
            raise self._error(f"list {folder or 'objects'}", exc) from exc

    def abort_stale_writes(self, prefix: str = "", older_than_s: float = 3600.0) -> int:
        below = join(self.prefix, check_prefix(prefix).strip("/"))
        below = below.rstrip("/") + "/" if below else ""
        cutoff = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=older_than_s)
        aborted = 0
        try:
            for page in self._boto.get_paginator("list_multipart_uploads").paginate(Bucket=self.bucket, Prefix=below):
                for upload in page.get("Uploads", []):
                    if upload["Initiated"] <= cutoff:
                        self._boto.abort_multipart_upload(
                            Bucket=self.bucket, Key=upload["Key"], UploadId=upload["UploadId"]
                        )
                        aborted += 1
        except Exception as exc:
            raise self._error("abort stale uploads", exc) from exc
        return aborted


def obstore_client(
    bucket: str,
    prefix: str,
    endpoint_url: str | None,
    access_key_id: str | None,
    secret_access_key: str | None,
    region: str,
) -> _ObStore:
    """The obstore client ``S3Store`` uses for ``bucket`` below ``prefix`` ("": the whole bucket); None for a
    credential: the client's own chain. ``StorageConfigError`` when obstore refuses the configuration."""
    config: dict[str, Any] = {"region": region}
    if endpoint_url:
        config["endpoint"] = endpoint_url
        config["virtual_hosted_style_request"] = False  # an on-premise endpoint serves buckets as paths
    if access_key_id and secret_access_key:
        config["access_key_id"] = access_key_id
        config["secret_access_key"] = secret_access_key
    options: ClientConfig = {"allow_http": bool(endpoint_url and endpoint_url.startswith("http://"))}
    try:
        return _ObStore(bucket, prefix=prefix or None, client_options=options, **config)
    except BaseError as exc:
        raise StorageConfigError(f"cannot configure the bucket {bucket!r}: {exc}") from exc


def boto_client(
    endpoint_url: str | None,
    access_key_id: str | None,
    secret_access_key: str | None,
    region: str | None,
    *,
    connections: int = 10,
) -> Any:
    """A boto3 S3 client configured as ``S3Store`` uses it: path-style buckets on an on-premise endpoint, at most
    ``connections`` pooled, and no CRC32 of every body (pwm hashes its bytes with sha256 already; a second hash
    would only cost CPU). None for a credential: boto3's own chain (environment, instance role)."""
    import boto3  # loaded only where a multipart upload or a stale-upload sweep needs it
    from botocore.config import Config

    return boto3.client(
        "s3",
        endpoint_url=endpoint_url,
        aws_access_key_id=access_key_id,
        aws_secret_access_key=secret_access_key,
        region_name=region,
        config=Config(
            s3={"addressing_style": "path"} if endpoint_url else {},
            max_pool_connections=connections,
            request_checksum_calculation="when_required",
            response_checksum_validation="when_required",
        ),
    )


def _code(exc: BaseException) -> str | None:
    """The S3 error code of a botocore ``ClientError`` (None for anything else)."""
    response = getattr(exc, "response", None)
    return response.get("Error", {}).get("Code") if isinstance(response, dict) else None


def _is_store(store: S3Store) -> ObjectStore:
    return store  # mypy checks here that S3Store satisfies the ObjectStore protocol

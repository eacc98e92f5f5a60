"""``open_store``: the backend a storage URL names. Empty: the local data folder; ``s3://bucket/prefix``: a bucket."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlsplit

from storage.base import ObjectStore
from storage.errors import StorageConfigError
from storage.local import LocalStore

DEFAULT_PART_SIZE = 8 * 1024 * 1024  # S3's minimum is 5 MiB; 8 MiB parts keep a 10 GB upload under 1,300 parts


def open_store(
    url: str,
    *,
    local_root: Path,
    endpoint_url: str | None = None,
    access_key_id: str | None = None,
    secret_access_key: str | None = None,
    region: str | None = None,
    part_size: int = DEFAULT_PART_SIZE,
) -> ObjectStore:
    """The store ``url`` names: ``""`` (or ``file://`` / a path) a ``LocalStore`` on ``local_root`` (or that
    path), ``s3://bucket[/prefix]`` an ``S3Store`` through ``endpoint_url`` (None: AWS) with the credentials given
    (None: the client's own chain: environment, instance role). ``StorageConfigError`` for anything else."""
    url = url.strip()
    if not url:
        return LocalStore(local_root)
    parts = urlsplit(url)
    if parts.scheme == "file":
        return LocalStore(Path(parts.path))
    if parts.scheme == "s3":
        if not parts.netloc:
            raise StorageConfigError(f"storage URL {url!r} names no bucket (s3://bucket/prefix)")
        from storage.s3 import S3Store  # the S3 client loads only where a bucket is used

        return S3Store(
            bucket=parts.netloc,
            prefix=parts.path.strip("/"),
            endpoint_url=endpoint_url or None,
            access_key_id=access_key_id or None,
            secret_access_key=secret_access_key or None,
            region=region or None,
            part_size=part_size,
        )
    if not parts.scheme:
        return LocalStore(Path(url))
    raise StorageConfigError(f"storage URL {url!r}: the scheme must be s3:// or file:// (or empty for the data folder)")

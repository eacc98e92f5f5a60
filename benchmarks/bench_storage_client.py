"""Which S3 client pwm's ``S3Store`` uses: boto3 (the convention) against obstore (Rust, said to be faster), on
pwm's own workload against a local SeaweedFS (``weed mini``), in one run.

Figures: small-object put and get in objects/s (sizes drawn from 50-300 KB like the replay buffer's sample blobs,
from 8 threads as ``put_many`` and the reader do), and one large multipart upload in MiB/s (8 MiB parts). The
ratio printed is obstore / boto3. The choice and why is in ``storage/s3.py``'s docstring: the figures decide only
if a client also has what the store needs (conditional multipart completion, listing and aborting stale uploads).
"""

from __future__ import annotations

import io
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import obstore
from boto3.s3.transfer import TransferConfig

from benchmarks._results import record
from storage.s3 import boto_client, obstore_client
from storage.seaweedfs import SeaweedServer, start_seaweedfs

THREADS = 8
PART = 8 * 1024 * 1024


def _blobs(count: int) -> list[bytes]:
    rng = np.random.default_rng(0)
    return [rng.bytes(int(rng.integers(50_000, 300_000))) for _ in range(count)]


def _rate(count: int, fn: Callable[[int], Any]) -> float:
    with ThreadPoolExecutor(THREADS) as pool:
        start = time.perf_counter()
        list(pool.map(fn, range(count)))
        return count / (time.perf_counter() - start)


def _boto3(server: SeaweedServer, blobs: list[bytes], big: bytes, run: str) -> tuple[float, float, float]:
    # Both clients configured as S3Store configures them: without it boto3 would also CRC32 every body.
    client = boto_client(**server.connection(), connections=THREADS * 2)
    b = server.bucket
    put = _rate(
        len(blobs), lambda i: client.put_object(Bucket=b, Key=f"{run}/boto/{i}", Body=blobs[i], IfNoneMatch="*")
    )
    get = _rate(len(blobs), lambda i: client.get_object(Bucket=b, Key=f"{run}/boto/{i}")["Body"].read())
    cfg = TransferConfig(multipart_threshold=PART, multipart_chunksize=PART, max_concurrency=THREADS)
    start = time.perf_counter()
    client.upload_fileobj(io.BytesIO(big), b, f"{run}/boto/big", Config=cfg)
    large = len(big) / (time.perf_counter() - start) / 2**20
    assert client.head_object(Bucket=b, Key=f"{run}/boto/big")["ContentLength"] == len(big)
    return put, get, large


def _obstore(server: SeaweedServer, blobs: list[bytes], big: bytes, run: str) -> tuple[float, float, float]:
    store = obstore_client(server.bucket, "", **server.connection())
    put = _rate(len(blobs), lambda i: obstore.put(store, f"{run}/ob/{i}", blobs[i], mode="create"))
    get = _rate(len(blobs), lambda i: obstore.get(store, f"{run}/ob/{i}").bytes())
    start = time.perf_counter()
    obstore.put(store, f"{run}/ob/big", io.BytesIO(big), chunk_size=PART, max_concurrency=THREADS)
    large = len(big) / (time.perf_counter() - start) / 2**20
    assert obstore.head(store, f"{run}/ob/big")["size"] == len(big)
    return put, get, large


def main(quick: bool) -> None:
    blobs = _blobs(64 if quick else 400)
    big = np.random.default_rng(1).bytes((24 if quick else 128) * 2**20)
    with tempfile.TemporaryDirectory(prefix="pwm-bench-s3-") as tmp, start_seaweedfs(Path(tmp)) as server:
        _boto3(server, blobs[:8], big[: PART * 2], "warm")  # warm both servers' paths and both clients' pools once
        _obstore(server, blobs[:8], big[: PART * 2], "warm")
        boto = _boto3(server, blobs, big, "run")
        ob = _obstore(server, blobs, big, "run")
    mean_kb = sum(map(len, blobs)) / len(blobs) / 1e3
    for label, unit, b_val, o_val in (
        ("small put", "objects/s", boto[0], ob[0]),
        ("small get", "objects/s", boto[1], ob[1]),
        ("multipart upload", "MiB/s", boto[2], ob[2]),
    ):
        note = f"{len(blobs)} objects of mean {mean_kb:.0f} KB, {THREADS} threads" if "small" in label else ""
        note = note or f"{len(big) // 2**20} MiB in {PART // 2**20} MiB parts, {THREADS} in flight"
        record(f"S3 {label} (obstore)", o_val, unit, baseline="boto3", baseline_value=b_val, note=note)
        print(
            f"S3 {label:<17} boto3 {b_val:8.1f} {unit:<9}  obstore {o_val:8.1f} {unit:<9}  "
            f"ratio obstore/boto3 {o_val / b_val:.2f}   ({note})"
        )

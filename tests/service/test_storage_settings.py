"""The ``storage`` settings section: its environment names, the local default unchanged, and a replay buffer whose
blobs live in a real SeaweedFS bucket (on SQLite and on PostgreSQL)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from sqlalchemy import select

from replay.errors import QuarantinedSampleError
from replay.schema import SampleRow
from service.runtime import get_store, open_buffer
from service.settings import load_settings
from storage import LocalStore, ObjectStore
from storage.s3 import S3Store
from storage.seaweedfs import SeaweedServer
from tests.replay.helpers import fake_sha, make_sample


def test_environment_names(monkeypatch: pytest.MonkeyPatch, data_dir: Path) -> None:
    monkeypatch.setenv("PWM_STORAGE__URL", "s3://fleet/pwm")
    monkeypatch.setenv("PWM_STORAGE__ENDPOINT_URL", "http://seaweedfs:8333")
    monkeypatch.setenv("PWM_STORAGE__ACCESS_KEY_ID", "key")
    monkeypatch.setenv("PWM_STORAGE__SECRET_ACCESS_KEY", "very-secret")
    monkeypatch.setenv("PWM_STORAGE__REGION", "eu-west-1")
    s = load_settings(data_dir=data_dir).storage
    assert (s.url, s.endpoint_url, s.access_key_id, s.region) == (
        "s3://fleet/pwm",
        "http://seaweedfs:8333",
        "key",
        "eu-west-1",
    )
    assert s.secret_access_key is not None and s.secret_access_key.get_secret_value() == "very-secret"
    assert "very-secret" not in repr(s) and "very-secret" not in str(s.model_dump())
    store = get_store(load_settings(data_dir=data_dir))
    assert isinstance(store, S3Store) and store.url == "s3://fleet/pwm"  # opening contacts no server


@pytest.mark.parametrize("url", ["s3:///nobucket", "gs://elsewhere"])
def test_unusable_urls_are_refused(url: str, data_dir: Path) -> None:
    with pytest.raises(ValidationError, match="storage.url"):
        load_settings(data_dir=data_dir, storage={"url": url})


def test_nothing_set_keeps_blobs_in_the_data_folder(data_dir: Path) -> None:
    settings = load_settings(data_dir=data_dir)
    store = get_store(settings)
    assert isinstance(store, LocalStore) and store.root == data_dir
    with open_buffer(settings) as buf:
        log = buf.register_log(fake_sha("a"), "a.mcap", 1)
        buf.add(log.id, [make_sample(0)])
        assert buf.blobs.root == settings.blob_dir
    assert len([p for p in settings.blob_dir.rglob("*") if p.is_file() and not p.name.startswith(".")]) == 1


def test_a_buffer_with_blobs_in_a_bucket(db_url: str, data_dir: Path, seaweedfs: SeaweedServer, s3_url: str) -> None:
    settings = load_settings(
        data_dir=data_dir,
        database_url=db_url,
        storage={"url": s3_url, **seaweedfs.connection()},
    )
    with open_buffer(settings) as buf:
        log = buf.register_log(fake_sha("a"), "a.mcap", 1)
        samples = [make_sample(i) for i in range(6)]
        ids = buf.add(log.id, samples)
        batch = buf.get(ids)
        for i, sample in enumerate(samples):  # 254 quantisation levels: at most half a level off
            assert np.abs(batch.x_past[i] - sample.x_past).max() <= 0.5 / 254 + 1e-7
            assert np.abs(batch.x_full[i] - sample.x_full).max() <= 0.5 / 254 + 1e-7
        assert buf.sample(4, "uniform").x_past.shape[0] == 4
        assert buf.check().ok
        bucket: ObjectStore = get_store(settings)
        assert not any(data_dir.joinpath("blobs").rglob("*"))  # nothing on the local disk
        with buf.engine.connect() as conn:
            key = conn.execute(select(SampleRow.blob_key).where(SampleRow.id == ids[0])).scalar_one()
        bucket.put(f"blobs/{key[:2]}/{key}", b"not the bytes the key names")  # bit rot in the bucket
        report = buf.check()  # found by the check before anything reads it
        assert not report.ok and any(f"sample {ids[0]}" in p and "sha256" in p for p in report.problems)
        with pytest.raises(QuarantinedSampleError, match="corrupt"):  # the first read quarantines the sample
            buf.get([ids[0]])
        report = buf.check()
        assert (
            report.ok
            and report.problems == []
            and [q.split(":")[0] for q in report.quarantined] == [f"sample {ids[0]}"]
        )
        assert buf.get(ids[1:]).ids == ids[1:]  # the others read as before
        orphan = buf.blobs.put(b"named by no row")
        assert buf.vacuum().orphans_removed == 1 and not buf.blobs.exists(orphan.key)

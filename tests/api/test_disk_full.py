"""An upload into a full disk (issue 31), over real HTTP on a real small filesystem: a 507 problem that keeps no file
and no row, the current model served all along, and the same upload accepted once space is freed."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from mcap.writer import CompressionType

from api.npy import encode_b64_npy
from tests.api.conftest import Checkpoint, LiveServer, make_settings, partial_road, register_model, wait_for
from tests.service.mcap_files import small_mcap_bytes
from tests.small_disk import small_disk

DISK_BYTES = 8 * 2**20


def _upload(client: httpx.Client, data: bytes, body: str) -> httpx.Response:
    if body == "multipart":
        return client.post("/v1/logs", files={"file": ("drive.mcap", data, "application/octet-stream")})
    return client.post("/v1/logs", content=data, headers={"Content-Type": "application/x-mcap"})


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


@pytest.mark.parametrize("body", ["raw", "multipart"])
def test_an_upload_into_a_full_disk_is_a_507_that_keeps_nothing_while_the_model_serves(
    live_server: Callable[..., LiveServer], tiny_models: tuple[Checkpoint, Checkpoint], tmp_path: Path, body: str
) -> None:
    data = small_mcap_bytes(messages=3000, seed=31, compression=CompressionType.NONE)  # ~0.7 MB, uncompressed
    sample = {"state": encode_b64_npy(partial_road()), "n": 1, "seed": 3}
    with small_disk(tmp_path / "disk", DISK_BYTES) as disk:
        # The data folder on the small disk; the database beside it, as a PostgreSQL server's would be.
        settings = make_settings(disk.path, database_url=f"sqlite:///{tmp_path / 'pwm.db'}", max_upload_bytes=2**22)
        register_model(settings, tiny_models[0])
        server = live_server(settings)
        with server.client() as client:
            wait_for(lambda: client.get("/readyz").status_code == 200)
            disk.fill(leave_bytes=len(data) // 2)  # the upload starts to stream, and the disk fills under it

            refused = _upload(client, data, body)
            assert refused.status_code == 507, refused.text
            assert refused.headers["content-type"].startswith("application/problem+json")
            assert int(refused.headers["retry-after"]) > 0
            problem = refused.json()
            assert problem["type"] == "urn:pwm:problem:insufficient-storage" and problem["status"] == 507
            assert "no space left" in problem["detail"] and problem["instance"] == "/v1/logs"
            assert _files(settings.upload_dir) == []  # not even the part that streamed before the disk filled
            assert client.get("/v1/logs").json()["total"] == 0
            served = client.post("/v1/sample", json=sample)
            assert served.status_code == 200 and served.json()["model_version"] == tiny_models[0].version
            assert client.get("/readyz").status_code == 200

            disk.free()
            accepted = _upload(client, data, body)
            assert accepted.status_code == 202, accepted.text
            assert accepted.json()["duplicate"] is False
            assert client.get("/v1/logs").json()["total"] == 1
        assert _files(settings.upload_dir) == [settings.upload_dir / f"{accepted.json()['sha256']}.mcap"]

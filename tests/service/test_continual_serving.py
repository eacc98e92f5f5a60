"""The product's promise in one test: while the API answers a steady stream of sampling requests, a drive is
uploaded over HTTP, ingested, a round fine-tunes and evaluates a candidate, the candidate is promoted, and the
responses switch to the new model version, with zero failed requests."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx

from api.npy import encode_b64_npy
from service.assembly import build_worker
from service.embedded import queue_local_log
from tests.api.conftest import LiveServer, partial_road
from tests.service.conftest import SimLogs, loop_settings, wait_for


def test_an_upload_becomes_a_promoted_model_under_live_traffic(
    sim_logs: SimLogs, data_dir: Path, sqlite_url: str
) -> None:
    settings = loop_settings(data_dir, sqlite_url, api={"model_poll_s": 0.2})
    worker, rt = build_worker(settings, name="loop-worker")
    try:
        queue_local_log(rt, sim_logs.train[0])
        queue_local_log(rt, sim_logs.val[0])
        worker.run(until_idle=True)
        first = rt.registry.current("world-model")
        assert first is not None

        with LiveServer(settings) as server, server.client() as client:
            wait_for(lambda: client.get("/readyz").status_code == 200, 60, "readiness")
            body = {"state": encode_b64_npy(partial_road()), "n": 2, "seed": 3}
            outcomes: list[tuple[int, str | None]] = []
            stop = threading.Event()

            def stream() -> None:
                with httpx.Client(base_url=server.url, timeout=60) as c:
                    while not stop.is_set():
                        answer = c.post("/v1/sample", json=body)
                        version = answer.json().get("model_version") if answer.status_code == 200 else None
                        outcomes.append((answer.status_code, version))
                        time.sleep(0.02)

            streamer = threading.Thread(target=stream, name="sample-stream")
            streamer.start()
            try:
                upload = client.post(
                    "/v1/logs",
                    content=sim_logs.train[1].read_bytes(),
                    headers={"Content-Type": "application/x-mcap", "X-Filename": "new-drive.mcap"},
                )
                assert upload.status_code == 202, upload.text
                log_id = upload.json()["log_id"]
                stop_worker = threading.Event()
                runner = threading.Thread(target=worker.run, kwargs={"stop": stop_worker}, name="worker")
                runner.start()
                try:
                    wait_for(
                        lambda: any(v not in (None, first.version) for _, v in outcomes[-5:]),
                        600,
                        "responses from the newly promoted model",
                    )
                    state = client.get("/v1/training").json()
                    logged = client.get(f"/v1/logs/{log_id}").json()
                finally:
                    stop_worker.set()
                    runner.join(timeout=120)
            finally:
                stop.set()
                streamer.join(timeout=60)

        assert outcomes and all(status == 200 for status, _ in outcomes), [o for o in outcomes if o[0] != 200][:5]
        versions = [v for _, v in outcomes]
        switch = next(i for i, v in enumerate(versions) if v != first.version)
        assert set(versions[:switch]) == {first.version}
        newest = rt.registry.current("world-model")
        assert newest is not None and newest.parent == first.version
        assert set(versions[switch:]) == {newest.version}  # no flapping back once swapped
        assert logged["status"] == "ok" and logged["samples"] > 0
        assert state["current_model"] == newest.version
        kinds = {job["kind"] for job in state["history"]}
        assert kinds == {"pseudo-gt", "fine-tune", "evaluate"}
    finally:
        rt.close()

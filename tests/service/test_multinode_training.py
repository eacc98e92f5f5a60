"""``torchrun --nnodes 2`` on hosts without a shared disk: two process groups (one process each), each with a data
folder of its own, rendezvous over TCP on 127.0.0.1, train one world model from a buffer whose blobs are in the
bucket; rank 0 publishes it once (in its folder and the bucket) and registers it once."""

from __future__ import annotations

import sys
from pathlib import Path

from service.runtime import get_store, open_runtime
from storage.seaweedfs import SeaweedServer
from tests.api.conftest import free_port
from tests.replay.helpers import fake_sha, make_sample
from tests.service.conftest import PWM
from tests.service.test_multihost import _host_settings, _spawn


def test_two_nodes_train_one_model_from_the_bucket(
    tmp_path: Path, pg_url: str, s3_url: str, seaweedfs: SeaweedServer
) -> None:
    observer = _host_settings(tmp_path / "observer", pg_url, s3_url, seaweedfs)
    with open_runtime(observer) as rt:
        log = rt.buffer.register_log(fake_sha("multinode"), "multinode.mcap", 1)
        rt.buffer.add(log.id, [make_sample(i, size=observer.perception.grid_size) for i in range(12)])
    assert not (tmp_path / "observer" / "blobs").exists()  # the samples' bytes are in the bucket only

    port = free_port()
    nodes = [tmp_path / f"node-{rank}" for rank in (0, 1)]
    procs = []
    for rank, folder in enumerate(nodes):
        settings = _host_settings(folder, pg_url, s3_url, seaweedfs)
        torchrun = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc_per_node", "1"]
        torchrun += ["--node_rank", str(rank), "--master_addr", "127.0.0.1", "--master_port", str(port)]
        procs.append(_spawn(settings, folder, "train", "--steps", "2", launcher=[*torchrun, str(PWM)]))
    codes = [p.wait(timeout=300) for p in procs]
    assert codes == [0, 0], [(n / "pwm.log").read_text()[-2000:] for n in nodes]

    with open_runtime(observer, with_buffer=False) as rt:
        (version,) = rt.registry.list("world-model")
    assert version.status == "promoted" and version.metrics["train"]["steps"] == 2
    assert Path(version.path) == nodes[0] / "checkpoints" / "world-model" / version.version
    assert not (nodes[1] / "checkpoints" / "world-model" / version.version).exists()  # rank 1 publishes nothing
    assert any((nodes[0] / "checkpoints" / "world-model" / "runs").glob("tiny-torchrun-*"))  # one group of two
    stored = get_store(observer).child(f"models/world-model/{version.version}")
    assert {o.key for o in stored.list()} >= {"MANIFEST.json", "ema.safetensors", "config.json"}

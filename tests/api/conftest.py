"""Fixtures for the API tests: tiny world models trained for a few steps (once per session) and a real uvicorn
server on a free port, talked to with httpx."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from numpy.typing import NDArray

from api.app import create_app
from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from service.serving import SamplingService
from service.settings import Settings, load_settings

GRID = 64  # the tiny preset's grid


@dataclass(frozen=True)
class Checkpoint:
    path: Path
    version: str


def road_states(count: int, seed: int, size: int = GRID) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Straight vertical roads: a full view, and a past view that saw only the lower half of the grid."""
    rng = np.random.default_rng(seed)
    full = np.zeros((count, N_CHANNELS, size, size), dtype=np.float32)
    for i in range(count):
        left = int(rng.integers(size // 4, size // 2))
        full[i, Channel.ROAD, :, left : left + int(rng.integers(4, 10))] = 1.0
        full[i, Channel.INTENSITY] = full[i, Channel.ROAD] * 0.3
        full[i, Channel.OBSERVED] = 1.0
    past = full.copy()
    past[:, Channel.ROAD, : size // 2] = UNSEEN_ROAD
    past[:, Channel.INTENSITY, : size // 2] = 0.0
    past[:, Channel.OBSERVED, : size // 2] = 0.0
    return past, full


def partial_road(size: int = GRID) -> NDArray[np.float32]:
    """A (3, H, W) partial state: road, intensity, observed."""
    past, _ = road_states(1, seed=123, size=size)
    return past[0, :3].copy()


def train_tiny(out_dir: Path, seed: int) -> Checkpoint:
    from worldmodel.sources import ArrayBatchSource
    from worldmodel.train import TrainConfig, train_world_model

    past, full = road_states(8, seed)
    config = TrainConfig(
        preset="tiny", steps=2, batch_size=2, warmup_steps=1, seed=seed, device="cpu", checkpoint_every=0
    )
    result = train_world_model(ArrayBatchSource(past, full, seed=seed), config, out_dir)
    assert result.checkpoint is not None and result.version is not None
    return Checkpoint(result.checkpoint, result.version)


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Checkpoint, Checkpoint]:
    """Two different tiny world models (the second one for hot swaps)."""
    root = tmp_path_factory.mktemp("tiny-models")
    return train_tiny(root / "a", seed=0), train_tiny(root / "b", seed=1)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class LiveServer:
    """The app under a real uvicorn in a background thread."""

    def __init__(self, settings: Settings, serving: SamplingService | None = None) -> None:
        self.settings = settings
        self.port = free_port()
        self.app = create_app(settings, serving=serving)
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self._run, name="uvicorn", daemon=True)

    def _run(self) -> None:
        asyncio.run(self.server.serve())

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)

    def client(self, **kwargs: object) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60, **kwargs)  # type: ignore[arg-type]


def make_settings(data_dir: Path, database_url: str | None = None, **api: object) -> Settings:
    return load_settings(
        data_dir=data_dir,
        database_url=database_url,
        api={"model_poll_s": 0.2, "max_samples_per_request": 16, **api},
        perception={"grid_size": 64},
    )


@pytest.fixture
def live_server(data_dir: Path) -> Iterator[Callable[..., LiveServer]]:
    """Starts servers on demand (``live_server(settings)``) and stops them all after the test."""
    started: list[LiveServer] = []

    def start(settings: Settings | None = None, serving: SamplingService | None = None) -> LiveServer:
        server = LiveServer(settings or make_settings(data_dir), serving)
        started.append(server.__enter__())
        return server

    yield start
    for server in reversed(started):
        server.__exit__(None, None, None)


@pytest.fixture
def ready_server(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> LiveServer:
    """A server on default settings whose registry holds the first tiny model (promoted, being the only one)."""
    settings = make_settings(data_dir)
    register_model(settings, tiny_models[0])
    return live_server(settings)


def register_model(settings: Settings, checkpoint: Checkpoint, promote: bool = False) -> None:
    """Record a checkpoint in the server's registry, as ``pwm train`` does."""
    from replay.db import make_engine, session_factory
    from replay.migrate import upgrade
    from service.registry import ModelRegistry

    engine = make_engine(settings.resolved_database_url)
    try:
        upgrade(engine)
        registry = ModelRegistry(session_factory(engine))
        registry.register("world-model", checkpoint.version, checkpoint.path, "tiny")
        if promote:
            registry.promote(checkpoint.version)
    finally:
        engine.dispose()


def wait_for(predicate: Callable[[], bool], timeout: float = 30.0) -> None:
    """Poll an observable condition of the server (its model catching up); no fixed sleeps."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.05)


def status_line(sock: socket.socket) -> str:
    """The status line of the answer on a raw socket ('' when the server closed without one)."""
    answer = b""
    while b"\r\n" not in answer:
        chunk = sock.recv(65536)
        if not chunk:
            break
        answer += chunk
    return answer.split(b"\r\n", 1)[0].decode("latin-1")

"""300 MB bodies against ``pwm serve`` in its own process: with a truthful ``Content-Length`` and chunked with
none, to ``POST /v1/sample`` and ``POST /v1/logs``. Each is a 413 while the server's peak RSS (``VmHWM``, read
from ``/proc``) grows by under 64 MB, and the server still answers afterwards.

The server runs in a child process (not ``LiveServer``'s thread) so its memory is its own; the bodies are
generated lazily in 1 MiB chunks so this process stays small too."""

from __future__ import annotations

import select
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

from api.npy import encode_b64_npy
from benchmarks.bench_api import serve_process
from perception.logscan import MAGIC
from tests.api.conftest import Checkpoint, make_settings, partial_road, register_model, status_line

BODY_BYTES = 300 * 10**6
CHUNK = 2**20
SAMPLE_LIMIT = 16 * 2**20  # a sampling body is buffered whole, so its limit is what it may cost in memory
UPLOAD_LIMIT = 64 * 2**20  # below the 300 MB sent, so the limit (not the end of the body) stops it
MAX_GROWTH = 64 * 2**20


@dataclass(frozen=True)
class ServeProcess:
    url: str
    port: int
    pid: int
    data_dir: Path

    def memory_bytes(self, field: str) -> int:
        """``VmHWM`` (peak resident set) or ``VmRSS`` of the server process, in bytes."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) * 1024
        raise AssertionError(f"{field} not in /proc/{self.pid}/status")


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, tiny_models: tuple[Checkpoint, Checkpoint]
) -> Iterator[ServeProcess]:
    """``pwm serve`` with a promoted tiny model and the body limits above, ready once the model is loaded."""
    root = tmp_path_factory.mktemp("rss")
    data_dir = root / "var"
    data_dir.mkdir()
    register_model(make_settings(data_dir), tiny_models[0], promote=True)
    limits = {
        "max_samples_per_request": "16",
        "max_sample_body_bytes": str(SAMPLE_LIMIT),
        "max_upload_bytes": str(UPLOAD_LIMIT),
    }
    with serve_process(data_dir, limits, extra_env={"OMP_NUM_THREADS": "1"}) as (url, pid):
        yield ServeProcess(url, int(urlsplit(url).port or 0), pid, data_dir)


def _chunks(total: int, start: bytes) -> Iterator[bytes]:
    """``total`` bytes beginning with ``start``, 1 MiB at a time, never held together."""
    piece = b"\0" * CHUNK
    first = start + piece[len(start) :]
    sent = 0
    while sent < total:
        size = min(CHUNK, total - sent)
        chunk = first if sent == 0 else piece
        yield chunk if size == CHUNK else chunk[:size]
        sent += size


def _send(server: ServeProcess, path: str, content_type: str, start: bytes, chunked: bool) -> tuple[str, int]:
    """POSTs a 300 MB body over a raw socket until the server answers (or closes); returns the status line and
    the body bytes that went out. A raw socket because the server answers before the body ends, which an HTTP
    client would report as a failed write rather than as the answer."""
    framing = "Transfer-Encoding: chunked" if chunked else f"Content-Length: {BODY_BYTES}"
    head = f"POST {path} HTTP/1.1\r\nHost: test\r\nContent-Type: {content_type}\r\n{framing}\r\n\r\n"
    sent = 0
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sock:
        sock.sendall(head.encode("latin-1"))
        try:
            for chunk in _chunks(BODY_BYTES, start):
                if select.select([sock], [], [], 0)[0]:
                    break  # the answer (or the close) is here: nothing more will be read
                sock.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n" if chunked else chunk)
                sent += len(chunk)
            else:
                if chunked:
                    sock.sendall(b"0\r\n\r\n")
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server closed after answering; the answer is already in the socket's buffer
        return status_line(sock), sent


def _normal_sample(client: httpx.Client) -> None:
    answer = client.post("/v1/sample", json={"state": encode_b64_npy(partial_road()), "n": 2, "seed": 1})
    assert answer.status_code == 200, answer.text
    assert answer.json()["shape"] == [2, 2, 64, 64]


@pytest.mark.parametrize(
    ("path", "content_type", "start", "limit"),
    [
        ("/v1/sample", "application/json", b'{"state": "', SAMPLE_LIMIT),
        # The MCAP magic first, so the upload store keeps reading (a wrong start is refused at once).
        ("/v1/logs", "application/octet-stream", MAGIC, UPLOAD_LIMIT),
    ],
    ids=["sample", "logs"],
)
def test_300_mb_bodies_are_413_with_bounded_rss(
    server: ServeProcess, path: str, content_type: str, start: bytes, limit: int
) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as client:
        _normal_sample(client)  # model loaded and run once: its memory is part of the baseline
        peak_before = server.memory_bytes("VmHWM")
        declared, declared_sent = _send(server, path, content_type, start, chunked=False)
        streamed, streamed_sent = _send(server, path, content_type, start, chunked=True)
        growth = server.memory_bytes("VmHWM") - peak_before
        assert declared == "HTTP/1.1 413 Request Entity Too Large"
        assert streamed == "HTTP/1.1 413 Request Entity Too Large"
        assert declared_sent < limit  # refused from the header, before the body was read
        assert limit <= streamed_sent < BODY_BYTES  # counted as it came and cut at the limit
        assert growth < MAX_GROWTH, f"peak RSS grew by {growth / 2**20:.1f} MiB"
        assert server.memory_bytes("VmRSS") - peak_before < MAX_GROWTH
        assert client.get("/healthz").json() == {"status": "ok"}
        _normal_sample(client)
        if path == "/v1/logs":
            assert client.get("/v1/logs").json()["total"] == 0  # neither upload was registered
            incoming = server.data_dir / "uploads" / ".incoming"
            assert incoming.is_dir() and not list(incoming.glob("*.part"))  # nor left on disk

"""Connection-level limits of the uvicorn server ``service.http_server.server_config`` builds (the one ``pwm serve``
and ``pwm run`` use), through a real uvicorn on 127.0.0.1 and raw sockets: past ``max_connections`` a request gets
503 at once; an idle keep-alive connection is closed after ``keep_alive_s``; an unfinished request
head above ``max_header_bytes`` is 400; a new connection that has not finished its first request head after
``header_timeout_s`` is closed (uvicorn has no such timeout of its own), which frees the slots slow-header
connections hold. Also OPTIONS and the ``Allow`` of a 405, which list every method of a path."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import pytest
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.http_server import server_config
from service.settings import Settings
from tests.api.conftest import LiveServer, make_settings, wait_for

MAX_CONNECTIONS = 4
KEEP_ALIVE_S = 1
MAX_HEADER_BYTES = 4096
HEADER_TIMEOUT_S = 3.0
PARTIAL_HEAD = b"GET /healthz HTTP/1.1\r\nHost: slow\r\n"  # never finished: no blank line


class FactoryServer(LiveServer):
    """:class:`LiveServer` with the production server config instead of uvicorn's defaults."""

    def __init__(self, settings: Settings) -> None:
        super().__init__(settings)
        config = server_config(self.app, settings, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)

    def open_connections(self) -> int:
        return len(self.server.server_state.connections)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FactoryServer]:
    data_dir = tmp_path_factory.mktemp("limits") / "var"
    data_dir.mkdir()
    settings = make_settings(
        data_dir,
        max_connections=MAX_CONNECTIONS,
        keep_alive_s=KEEP_ALIVE_S,
        max_header_bytes=MAX_HEADER_BYTES,
        header_timeout_s=HEADER_TIMEOUT_S,
    )
    live = FactoryServer(settings).__enter__()
    yield live
    live.__exit__(None, None, None)


def _connect(server: FactoryServer) -> socket.socket:
    return socket.create_connection(("127.0.0.1", server.port), timeout=10)


def _response(sock: socket.socket) -> tuple[str, dict[str, str], bytes]:
    """Status line, headers and body of one response (Content-Length framed, as uvicorn sends these)."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        assert chunk, f"connection closed before a response: {data!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    status, *lines = head.decode("latin-1").split("\r\n")
    headers = {name.lower(): value.strip() for name, _, value in (line.partition(":") for line in lines)}
    while len(body) < int(headers.get("content-length", "0")):
        chunk = sock.recv(65536)
        assert chunk
        body += chunk
    return status, headers, body


def _get(server: FactoryServer, path: str = "/healthz", extra: bytes = b"") -> tuple[str, dict[str, str], bytes]:
    with _connect(server) as sock:
        sock.sendall(f"GET {path} HTTP/1.1\r\nHost: t\r\n".encode() + extra + b"Connection: close\r\n\r\n")
        return _response(sock)


def _still_open(sock: socket.socket, wait_s: float) -> bool:
    """Whether the server left ``sock`` open for ``wait_s`` (no EOF, nothing sent)."""
    sock.settimeout(wait_s)
    try:
        return sock.recv(1) != b""
    except TimeoutError:
        return True
    except ConnectionError:
        return False


def test_the_settings_reach_uvicorn(server: FactoryServer) -> None:
    config = server.server.config
    assert config.limit_concurrency == MAX_CONNECTIONS
    assert config.timeout_keep_alive == KEEP_ALIVE_S
    assert config.h11_max_incomplete_event_size == MAX_HEADER_BYTES
    assert isinstance(config.http, type) and issubclass(config.http, H11Protocol)  # where max_header_bytes applies
    assert config.http.header_timeout_s == HEADER_TIMEOUT_S


def test_past_max_connections_a_request_gets_503_at_once_and_slow_headers_hold_their_slots(
    server: FactoryServer,
) -> None:
    wait_for(lambda: server.open_connections() == 0)
    slow: list[socket.socket] = []
    try:
        # uvicorn counts the requesting connection too: with MAX_CONNECTIONS - 2 others open a request is served...
        for _ in range(MAX_CONNECTIONS - 2):
            slow.append(_connect(server))
            slow[-1].sendall(PARTIAL_HEAD)
        wait_for(lambda: server.open_connections() == MAX_CONNECTIONS - 2)
        assert _get(server)[0] == "HTTP/1.1 200 OK"
        # ...and with MAX_CONNECTIONS - 1 it is refused, at once rather than queued.
        slow.append(_connect(server))
        slow[-1].sendall(PARTIAL_HEAD)
        wait_for(lambda: server.open_connections() == MAX_CONNECTIONS - 1)
        started = time.monotonic()
        status, headers, body = _get(server)
        assert status == "HTTP/1.1 503 Service Unavailable" and body == b"Service Unavailable"
        assert headers["content-type"].startswith("text/plain")  # uvicorn's own answer, not a problem document
        assert time.monotonic() - started < 2.0
        # Connections that never finish their headers outlive the keep-alive timeout...
        assert all(_still_open(sock, KEEP_ALIVE_S + 0.5) for sock in slow[:1])
        assert all(_still_open(sock, 0.05) for sock in slow[1:])
        assert _get(server)[0] == "HTTP/1.1 503 Service Unavailable"
        # ...but not the header deadline: the server closes them and serves again, the clients still connected.
        for sock in slow:
            assert not _still_open(sock, HEADER_TIMEOUT_S + 2.0)
        wait_for(lambda: server.open_connections() == 0)
        assert _get(server)[0] == "HTTP/1.1 200 OK"
    finally:
        for sock in slow:
            sock.close()


def test_a_connection_that_never_finishes_its_first_head_is_closed_after_header_timeout_s(
    server: FactoryServer,
) -> None:
    with _connect(server) as sock:
        opened = time.monotonic()
        for _ in range(2):  # a byte now and then does not extend the deadline
            sock.sendall(PARTIAL_HEAD[:8])
            time.sleep(0.5)
        sock.settimeout(HEADER_TIMEOUT_S + 5)
        assert sock.recv(1) == b""  # EOF: the server closed it
        held = time.monotonic() - opened
    assert 0.9 * HEADER_TIMEOUT_S <= held < HEADER_TIMEOUT_S + 2, held
    # A head finished in time is answered, whatever came before it on other connections.
    assert _get(server)[0] == "HTTP/1.1 200 OK"


def test_an_idle_keep_alive_connection_is_closed_after_keep_alive_s(server: FactoryServer) -> None:
    with _connect(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
        status, headers, _ = _response(sock)
        assert status == "HTTP/1.1 200 OK" and headers.get("connection") != "close"
        idle_from = time.monotonic()
        sock.settimeout(KEEP_ALIVE_S + 5)
        assert sock.recv(1) == b""  # EOF: the server closed it
        idle = time.monotonic() - idle_from
    assert 0.8 * KEEP_ALIVE_S <= idle < KEEP_ALIVE_S + 2, idle


def test_an_unfinished_request_head_above_max_header_bytes_is_400(server: FactoryServer) -> None:
    small = b"X-Pad: " + b"a" * (MAX_HEADER_BYTES // 2) + b"\r\n"
    assert _get(server, extra=small)[0] == "HTTP/1.1 200 OK"
    # The bound is on what is buffered of a head still incomplete: past it the server answers before the head
    # ends (a head that arrives whole in one read is parsed whatever its size; the docs say so).
    with _connect(server) as sock:
        sock.sendall(PARTIAL_HEAD + b"X-Pad: " + b"a" * (2 * MAX_HEADER_BYTES) + b"\r\n")
        status, headers, _ = _response(sock)
        assert status == "HTTP/1.1 400 Bad Request" and headers.get("connection") == "close"
        sock.settimeout(5.0)
        while sock.recv(65536):  # the rest of uvicorn's plain-text body, then EOF: the server closed it
            pass


@pytest.mark.parametrize(
    ("path", "allow"),
    [
        ("/v1/logs", "GET, HEAD, POST, OPTIONS"),
        ("/v1/sample", "POST, OPTIONS"),
        ("/healthz", "GET, HEAD, OPTIONS"),
        ("/v1/logs/1", "GET, HEAD, OPTIONS"),
    ],
)
def test_options_and_405_list_every_method_of_the_path(server: FactoryServer, path: str, allow: str) -> None:
    with server.client() as client:
        options = client.options(path)
        assert options.status_code == 204 and options.headers["allow"] == allow and options.content == b""
        refused = client.request("PUT", path)
        assert refused.status_code == 405 and refused.headers["allow"] == allow
        assert refused.headers["content-type"].startswith("application/problem+json")
        assert client.options("/no/such/path").status_code == 404

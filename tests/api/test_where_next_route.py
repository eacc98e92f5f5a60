"""``GET /v1/where-next`` over real HTTP (uvicorn): its bad-input answers are RFC 9457 problems with the right 4xx,
never a 500, and a stored map is read back. The map is written by ``replay.where_next`` into a real SQLite file
(the tiles' values are the test's own: the map job itself is tested in tests/service/test_where_next.py)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from api.problems import PROBLEM_JSON
from perception.uncertainty_tiles import Tile
from tests.api.conftest import LiveServer, make_settings

STORED_M = 8.0


def _tile(log_id: int, ix: int, score: float) -> Tile:
    return Tile(log_id, ix, 0, STORED_M, 10.0 * score, 10, 0, (1,), None, None, score)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A server over a buffer of one log and a stored map of three 8 m tiles."""
    from replay import where_next as store
    from service.runtime import open_runtime

    data_dir = tmp_path_factory.mktemp("where-next-route")
    settings = make_settings(data_dir)
    with open_runtime(settings) as rt:
        log_id = rt.buffer.register_log(hashlib.sha256(b"wn").hexdigest(), "wn.mcap", 1, split="train").id
        tiles = [_tile(log_id, 0, 0.2), _tile(log_id, 1, 0.6), _tile(log_id, 2, 0.4)]
        store.write_map(rt.factory, store.MapHeader("wm-test", STORED_M, 10.0, 1, 1, True, {}), tiles)
    with LiveServer(settings) as live:
        yield live


def _problem(answer: httpx.Response, status: int) -> dict[str, object]:
    assert answer.status_code == status, answer.text
    assert answer.headers["content-type"].startswith(PROBLEM_JSON)
    body = answer.json()
    assert body["status"] == status and body["title"] and body["detail"], body
    return body  # type: ignore[no-any-return]


def test_a_stored_map_is_ranked_at_its_own_and_a_coarser_tile(server: LiveServer) -> None:
    with server.client() as http:
        fine = http.get("/v1/where-next", params={"top": 2}).raise_for_status().json()
        coarse = http.get("/v1/where-next", params={"top": 5, "tile_m": 16}).raise_for_status().json()
    assert [p["tile_centre"][0] for p in fine["places"]] == [12.0, 20.0]  # tiles 1 and 2, best first
    assert fine["tile_m"] == STORED_M and fine["stale"] is True  # no model is promoted here
    assert coarse["tile_m"] == 16.0 and len(coarse["places"]) == 2  # tiles 0 + 1 merged, tile 2 alone


@pytest.mark.parametrize(
    ("params", "status", "field"),
    [
        ({"top": 0}, 422, "top"),
        ({"top": 1001}, 422, "top"),
        ({"top": "many"}, 422, "top"),
        ({"tile_m": 0}, 422, "tile_m"),
        ({"tile_m": -8}, 422, "tile_m"),
        ({"tile_m": "wide"}, 422, "tile_m"),
        ({"tile_m": 12}, 400, "multiple"),  # positive, but not a whole multiple of the stored 8 m
        ({"tile_m": 4}, 400, "multiple"),  # finer than the stored tiles
    ],
)
def test_bad_top_and_tile_values_are_4xx_problems(
    server: LiveServer, params: dict[str, object], status: int, field: str
) -> None:
    with server.client() as http:
        body = _problem(http.get("/v1/where-next", params=params), status)
    assert field in str(body), body


def test_no_map_yet_is_a_404_problem(data_dir: Path, live_server: object) -> None:
    server = live_server(make_settings(data_dir))  # type: ignore[operator]
    with server.client() as http:
        for path in ("/v1/where-next", "/v1/where-next/logs", "/v1/where-next/logs/1/map.png"):
            body = _problem(http.get(path), 404)
            assert "where-next map" in str(body["detail"]), (path, body)

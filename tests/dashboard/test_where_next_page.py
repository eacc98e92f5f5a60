"""The Where next page in a real browser: the top places of a stored map, each log's map picture, and a link from
a place to its state on the Explore page."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from typing import Any

import pytest

from service.registry import WORLD_MODEL
from service.settings import Settings
from tests.api.conftest import Checkpoint, LiveServer, register_model
from tests.dashboard.conftest import API_KEY, PageWatch, dashboard_settings, save_screenshot
from tests.service.test_where_next import _state


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory, tiny_model: Checkpoint) -> Iterator[tuple[str, Settings]]:
    """A server over a buffer of two logs and a where-next map computed with the promoted tiny model (its URL), and
    the settings it runs with."""
    from service.runtime import open_runtime
    from service.where_next import compute_map
    from worldmodel.model import WorldModel

    data_dir = tmp_path_factory.mktemp("where-next-page")
    settings = dashboard_settings(data_dir)
    settings = settings.model_copy(
        update={"where_next": settings.where_next.model_copy(update={"states_per_log": 2, "samples": 2})}
    )
    register_model(settings, tiny_model, promote=True)
    with open_runtime(settings) as rt:
        for name, rows in (("seen", 32), ("unseen", 6)):
            record = rt.buffer.register_log(hashlib.sha256(name.encode()).hexdigest(), f"{name}.mcap", 1, split="train")
            rt.buffer.add(record.id, [_state(i, rows) for i in range(4)])
        current = rt.registry.current(WORLD_MODEL)
        assert current is not None
        compute_map(settings, rt.factory, rt.buffer, WorldModel.load(current.path, device="cpu"), current.version)
    with LiveServer(settings) as server:
        yield server.url, settings


def test_where_next_page_shows_places_maps_and_links_to_states(
    mapped: tuple[str, Settings], page: tuple[Any, PageWatch]
) -> None:
    mapped_url, _ = mapped
    browser_page, watch = page
    browser_page.goto(f"{mapped_url}/where-next")
    rows = browser_page.locator("#places tbody tr")
    rows.first.wait_for()
    assert rows.count() >= 2
    images = browser_page.locator("#maps img")
    images.nth(1).wait_for()
    assert images.count() == 2
    widths = browser_page.eval_on_selector_all("#maps img", "els => els.map(e => e.complete ? e.naturalWidth : 0)")
    assert all(w > 0 for w in widths), widths  # the PNGs decoded
    save_screenshot(browser_page, "where-next")
    link = browser_page.locator("#places a.state-link").first
    state = link.inner_text().strip().lstrip("#")
    link.click()
    browser_page.wait_for_url(f"**/explore?state={state}")
    browser_page.wait_for_function(f"document.getElementById('state-id').value === '{state}'")
    assert _chosen(browser_page).startswith(f"#{state} "), _chosen(browser_page)
    assert ".mcap frame " in _chosen(browser_page), _chosen(browser_page)  # with its log and frame, not the id alone
    assert watch.errors == []


def test_with_protected_reads_a_place_link_opens_its_state_once_the_key_is_entered(
    mapped: tuple[str, Settings], page: tuple[Any, PageWatch]
) -> None:
    """A link followed in a tab without the key: the state stays chosen through the reload the key triggers."""
    _, settings = mapped
    protected = settings.model_copy(
        update={"api": settings.api.model_copy(update={"api_key": API_KEY, "protect_reads": True})}
    )
    browser_page, watch = page
    with LiveServer(protected) as server, server.client() as http:
        state = http.get("/v1/where-next", headers={"X-API-Key": API_KEY}).json()["places"][0]["state_ids"][0]
        browser_page.goto(f"{server.url}/explore?state={state}")
        browser_page.wait_for_selector("#notice:not([hidden])")  # 401: no key in this tab yet
        browser_page.fill("#api-key", API_KEY)
        browser_page.click("#key-form button[type=submit]")
        browser_page.wait_for_function("document.getElementById('state-id').options.length > 1")
        browser_page.wait_for_function(f"document.getElementById('state-id').value === '{state}'")
        assert ".mcap frame " in _chosen(browser_page), _chosen(browser_page)
        assert browser_page.is_hidden("#notice")
    assert watch.besides(401) == []


def _chosen(browser_page: Any) -> str:
    return str(browser_page.eval_on_selector("#state-id", "s => s.options[s.selectedIndex].text"))

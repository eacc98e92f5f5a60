"""The Where next page in a real browser: the top places of a stored map, each log's map picture, and a link from
a place to its state on the Explore page."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from typing import Any

import pytest

from service.registry import WORLD_MODEL
from tests.api.conftest import Checkpoint, LiveServer, register_model
from tests.dashboard.conftest import PageWatch, dashboard_settings, save_screenshot
from tests.service.test_where_next import _state


@pytest.fixture(scope="module")
def mapped_url(tmp_path_factory: pytest.TempPathFactory, tiny_model: Checkpoint) -> Iterator[str]:
    """A server over a buffer of two logs and a where-next map computed with the promoted tiny model."""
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
        yield server.url


def test_where_next_page_shows_places_maps_and_links_to_states(mapped_url: str, page: tuple[Any, PageWatch]) -> None:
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
    assert watch.errors == []

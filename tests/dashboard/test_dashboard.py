"""The dashboard in a real browser against the real service: an upload through the page reaches the table, a
corrupt one shows why it was refused, Explore's samples are the API's, promotion needs the key, and every page
loads without a console error or a failed request (screenshots of each at the end)."""

from __future__ import annotations

import io
import re
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from api.dashboard.router import PAGES as DASHBOARD_PAGES
from tests.api.conftest import register_model, train_tiny
from tests.dashboard.conftest import (
    API_KEY,
    PageWatch,
    Service,
    dashboard_settings,
    save_screenshot,
)
from tests.service.mcap_files import small_mcap_bytes

# Every page the dashboard serves, by its template's name.
PAGES = {page.template.removesuffix(".html"): page.path for page in DASHBOARD_PAGES}


def use_key(page: Any, key: str = API_KEY) -> None:
    page.fill("#api-key", key)
    page.click("#key-form button[type=submit]")
    page.wait_for_selector("#key-state:has-text('key in use')")


def upload(page: Any, service: Service, name: str, data: bytes) -> str:
    page.goto(service.url + "/upload")
    use_key(page)
    page.set_input_files("#log-file", {"name": name, "mimeType": "application/octet-stream", "buffer": data})
    page.click("#upload-form button[type=submit]")
    page.wait_for_function(
        "() => /ingested|Refused/.test(document.getElementById('upload-status').textContent)", timeout=60_000
    )
    return str(page.inner_text("#upload-status"))


def test_an_uploaded_log_appears_in_the_table_with_its_samples(
    service: Service, sim_log: Path, page: tuple[Any, PageWatch]
) -> None:
    tab, watch = page
    status = upload(tab, service, sim_log.name, sim_log.read_bytes())
    match = re.search(r"Log (\d+) ingested \((ok|partial)\): (\d+) samples", status)
    assert match, status
    log_id, samples = int(match.group(1)), int(match.group(3))
    assert float(tab.get_attribute("#upload-bar", "value") or 0) == 1.0
    with httpx.Client(base_url=service.url) as client:
        assert client.get(f"/v1/logs/{log_id}").json()["samples"] == samples > 0
    tab.click("#log-link")
    row = tab.wait_for_selector(f"#logs tr[data-log-id='{log_id}']")
    assert row is not None
    assert sim_log.name in row.inner_text()
    assert int(tab.inner_text(f"#logs tr[data-log-id='{log_id}'] td.samples")) == samples
    assert watch.errors == []


def test_refused_uploads_show_their_reason(service: Service, page: tuple[Any, PageWatch]) -> None:
    tab, watch = page
    corrupt = upload(tab, service, "corrupt.mcap", b"this is not a drive log" * 100)
    assert "Refused: 422 not an MCAP file" in corrupt
    assert watch.besides(422) == []  # the 422 itself is the refusal shown
    # A whole MCAP file without a point cloud is accepted, then refused by ingestion; the table says why.
    no_lidar = upload(tab, service, "no-lidar.mcap", small_mcap_bytes(seed=99))
    match = re.search(r"Log (\d+) not ingested \((refused|failed)\): (.+)", no_lidar)
    assert match and "no point-cloud topic" in match.group(3), no_lidar
    tab.goto(service.url + "/buffer")
    cell = tab.wait_for_selector(f"#logs tr[data-log-id='{match.group(1)}'] td.status-{match.group(2)}")
    assert cell is not None and match.group(3).strip() in cell.inner_text()


def test_explore_shows_n_samples_and_downloads_the_apis_arrays(
    service: Service, page: tuple[Any, PageWatch], tmp_path: Path
) -> None:
    tab, watch = page
    with httpx.Client(base_url=service.url, timeout=60) as client:
        split = next(
            s for s in ("val", "train") if client.get("/v1/replay/states", params={"split": s}).json()["total"]
        )
        state_id = client.get("/v1/replay/states", params={"split": split}).json()["items"][0]["id"]
        x_past = client.get(f"/v1/replay/states/{state_id}").content
    tab.goto(service.url + "/explore")
    use_key(tab)
    tab.select_option("#split", split)
    tab.wait_for_selector(f"#state-id option[value='{state_id}']", state="attached")
    tab.select_option("#state-id", str(state_id))
    tab.fill("#n", "3")
    tab.fill("#seed", "21")
    tab.fill("#temperature", "0.9")
    tab.click("#run")
    tab.wait_for_selector("#download:not([hidden])")
    assert tab.locator("#samples canvas").count() == 3
    assert tab.locator("#inputs canvas").count() == 2  # x_past and x_full
    # Mean, and the API's uncertainty outputs: std, entropy of the mean, calibrated probability.
    labels = [tab.locator("#summary canvas").nth(i).get_attribute("aria-label") for i in range(4)]
    assert tab.locator("#summary canvas").count() == 4
    assert labels[1:] == [
        "per-cell std (0 to 0.5)",
        "entropy of the mean (0 to 1 bit)",
        "calibrated road probability (T = 1, none fitted)",  # the tiny model records no fitted temperature
    ]
    with tab.expect_download() as download:
        tab.click("#download")
    downloaded = np.load(download.value.path())
    with httpx.Client(base_url=service.url, timeout=60) as client:
        answer = client.post(
            "/v1/sample",
            params={"n": 3, "seed": 21, "temperature": 0.9},
            content=x_past,
            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npy", "X-API-Key": API_KEY},
        )
    expected = np.load(io.BytesIO(answer.content))
    assert downloaded.shape == expected.shape == (3, 2, 64, 64)
    np.testing.assert_allclose(downloaded.astype(np.float32), expected.astype(np.float32), atol=1e-3)
    assert watch.errors == []


def test_promotion_without_the_key_is_refused_in_the_page(
    service: Service, page: tuple[Any, PageWatch], tmp_path: Path
) -> None:
    tab, watch = page
    candidate = train_tiny(tmp_path / "b", seed=1)
    register_model(service.settings, candidate)
    tab.goto(service.url + "/models")
    button = tab.wait_for_selector(f"#models tr[data-version='{candidate.version}'] button")
    assert button is not None and button.inner_text() == "Promote"
    button.click()
    tab.wait_for_selector("#action.bad")
    assert "refused: this server needs the API key" in tab.inner_text("#action")
    with httpx.Client(base_url=service.url) as client:
        assert client.get("/v1/models/current").json()["promoted"]["version"] == service.model.version
    assert watch.besides(401) == []  # the 401 is the refusal shown
    use_key(tab)
    tab.click(f"#models tr[data-version='{candidate.version}'] button")
    tab.wait_for_selector("#action.good")
    with httpx.Client(base_url=service.url) as client:
        assert client.get("/v1/models/current").json()["promoted"]["version"] == candidate.version
        # Leave the first model promoted again for the page tour below (a rollback through the API).
        client.post(f"/v1/models/{service.model.version}/promote", headers={"X-API-Key": API_KEY})


def test_the_gate_chart_shows_the_nearest_cell_baseline_and_the_label_source(
    service: Service, page: tuple[Any, PageWatch], tmp_path: Path
) -> None:
    """The real evaluate job scores the model and the nearest-observed-cell fill on the same validation states of
    an unlabelled drive; the Training page draws both per round and says the road came from pwm itself."""
    from service.assembly import build_worker
    from service.ingestion import file_sha256, ingest_into_buffer
    from sim.log import SimConfig, simulate_log

    drive = tmp_path / "unlabelled-val.mcap"
    # The smallest world the simulator makes (its raster time grows with the area); the 8 s drive needs ~80 m.
    simulate_log(
        drive,
        SimConfig(
            seed=5, world="grid", duration_s=8.0, beams=16, columns=720, moving_cars=0, size_m=200.0, labels=False
        ),
    )
    # Poses from the simulator's odometry: this test is about the evaluation and its chart, not KISS-ICP.
    perception = service.settings.perception.model_copy(update={"odometry": "log"})
    ingest_settings = service.settings.model_copy(update={"perception": perception})
    worker, rt = build_worker(service.settings, name="dashboard-evaluator", kinds=["evaluate"], policy=False)
    try:
        # A validation drive by designation (as an operator's fixed one), so the job has states to score.
        rt.buffer.register_log(file_sha256(drive), drive.name, drive.stat().st_size, split="val")
        assert ingest_into_buffer(drive, rt.buffer, ingest_settings).samples > 0
        job = rt.queue.enqueue("evaluate", {"version": service.model.version, "round": 1})
        worker.run(until_idle=True)
        assert rt.queue.get(job.id).status == "done"
        evaluation = rt.registry.get(service.model.version, "world-model").metrics["eval"]
    finally:
        rt.close()
    [metric] = [k for k in evaluation["gate"] if k.startswith("mean_unobserved@")]
    nearest = evaluation["baseline"]["nearest_observed"][metric]
    assert isinstance(nearest, float) and 0.0 <= nearest <= 100.0
    assert evaluation["label_sources"] == {"geometric": evaluation["states"]}
    assert "geometric road classifier" in evaluation["label_warning"]
    tab, watch = page
    tab.goto(service.url + "/training")
    tab.wait_for_selector("#iou .main-svg")
    tab.wait_for_function(
        "() => document.getElementById('iou').data && document.getElementById('iou').data.length == 2"
    )
    traces = tab.evaluate("document.getElementById('iou').data.map((t) => ({name: t.name, x: t.x, y: t.y}))")
    assert [t["name"] for t in traces] == ["model", "nearest observed cell"]
    assert traces[0]["x"] == traces[1]["x"] == [1]
    assert traces[0]["y"] == [evaluation["gate"][metric]] and traces[1]["y"] == [nearest]
    labels = tab.inner_text("#iou-labels")
    assert f"geometric ({evaluation['states']} states)" in labels and "Warning: 100 % of the states" in labels
    assert tab.get_attribute("#iou-labels", "class") == "bad"
    assert watch.errors == []


def test_every_page_loads_cleanly_on_desktop_and_phone(service: Service, page: tuple[Any, PageWatch]) -> None:
    tab, watch = page
    ready = {
        "overview": "#buffer dd:not(:has-text('loading'))",
        "buffer": "#logs tbody tr",
        "training": "#loss .main-svg",
        "models": "#models tbody tr",
        "explore": "#state-id option",
        "upload": "#upload-form",
        "where_next": "#map-status:not(:empty)",
    }
    tab.goto(service.url + "/")
    use_key(tab)  # kept in sessionStorage for the rest of the tab's life
    for name, path in PAGES.items():
        tab.goto(service.url + path)
        tab.wait_for_selector(ready[name], state="attached")
        tab.wait_for_load_state("networkidle")
        assert tab.locator("h1").inner_text() == tab.title().split(" · ")[0]
        # Keyboard: the first Tab stops on the skip link, the next one on the navigation's first link.
        tab.keyboard.press("Tab")
        assert tab.evaluate("document.activeElement.className") == "skip"
        tab.keyboard.press("Tab")
        assert tab.evaluate("document.activeElement.getAttribute('href')") == "/"
        tab.evaluate("document.activeElement.blur()")
        if name == "explore":  # the key entered on the first page is still in use here: sample with it
            tab.click("#run")
            tab.wait_for_selector("#download:not([hidden])")
        if name == "where_next":  # no model was promoted here, so no map was computed: one 404, and the page says so
            assert "No where-next map yet" in tab.inner_text("#map-status")
            expect_no_map_only(watch)
        assert watch.errors == [], (name, watch.errors)
        save_screenshot(tab, name)
    tab.set_viewport_size({"width": 390, "height": 844})
    for name, path in PAGES.items():
        tab.goto(service.url + path)
        tab.wait_for_load_state("networkidle")
        overflow = tab.evaluate("document.documentElement.scrollWidth - window.innerWidth")
        assert overflow <= 0, f"{name} is wider than a phone screen by {overflow} px"
        if name == "overview":
            save_screenshot(tab, "overview-phone")
        if name == "where_next":
            expect_no_map_only(watch)
    assert watch.errors == []


def expect_no_map_only(watch: PageWatch) -> None:
    """The where-next page's one 404 (no map yet) is its expected answer; anything else is a failure."""
    assert watch.besides(404) == [], watch.errors
    assert len(watch.errors) == 2 and "/v1/where-next?" in watch.errors[0], watch.errors  # the answer, its console line
    watch.errors.clear()


def test_with_protected_reads_the_pages_open_and_the_data_needs_the_key(
    tmp_path: Path, tiny_model: Any, page: tuple[Any, PageWatch]
) -> None:
    from tests.api.conftest import LiveServer

    settings = dashboard_settings(tmp_path, api_key=API_KEY, protect_reads=True)
    register_model(settings, tiny_model, promote=True)
    tab, _ = page
    with LiveServer(settings) as server:
        response = tab.goto(server.url + "/models")
        assert response is not None and response.status == 200
        tab.wait_for_selector("#notice:not([hidden])")
        assert "Enter the server's API key" in tab.inner_text("#notice")
        use_key(tab)
        tab.wait_for_selector(f"#models tr[data-version='{tiny_model.version}']")
        assert tab.is_hidden("#notice")

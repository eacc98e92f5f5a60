"""Fixtures for the dashboard's browser tests: the real service (uvicorn, a SQLite buffer, a tiny promoted model
and an ingest worker in threads) and Debian's Chromium driven by Playwright. Everything skips, with the reason,
when /usr/bin/chromium or Playwright is missing; nothing is ever downloaded."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from service.settings import Settings, load_settings
from service.settings_small import SMALL_LOOP
from tests.api.conftest import Checkpoint, LiveServer, register_model, train_tiny

CHROMIUM = Path(os.environ.get("PWM_TEST_CHROMIUM", "/usr/bin/chromium"))
API_KEY = "dashboard-test-key"
# Screenshots of every page land here (a test artefact, ignored by git). The committed ones in docs/dashboard/ show
# a real `make run` model instead: docs/dashboard/capture.py takes them from a running service.
ARTEFACTS = Path(os.environ.get("PWM_TEST_ARTEFACTS", Path(__file__).resolve().parents[2] / ".artefacts")) / "dashboard"


def dashboard_settings(data_dir: Path, **api: Any) -> Settings:
    """Small perception windows so an 8 s simulated drive yields samples; geometric road labels (no labeller jobs);
    no continual-learning policy (these tests drive the pages, not the loop)."""
    return load_settings(
        data_dir=data_dir,
        database_url=f"sqlite:///{data_dir / 'pwm.db'}",
        api={"model_poll_s": 0.2, "max_samples_per_request": 16, **api},
        perception=SMALL_LOOP["perception"],
        road_labeller={"mode": "geometric"},
        scheduler={"enabled": False},
        worldmodel={"preset": "tiny", "device": "cpu", "num_threads": 1},
    )


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Checkpoint:
    return train_tiny(tmp_path_factory.mktemp("dashboard-model") / "a", seed=0)


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One short simulated drive, as a robot would upload it."""
    from sim.log import SimConfig, simulate_log

    path = tmp_path_factory.mktemp("dashboard-logs") / "drive-3.mcap"
    simulate_log(
        path, SimConfig(seed=3, world="grid", duration_s=8.0, beams=16, columns=720, moving_cars=2, size_m=300.0)
    )
    return path


class IngestWorker:
    """The real worker, limited to ingestion, in a thread (what ``pwm worker --kinds ingest`` runs)."""

    def __init__(self, settings: Settings) -> None:
        from service.assembly import build_worker

        self.worker, self.runtime = build_worker(settings, name="dashboard-test-worker", kinds=["ingest"], policy=False)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.worker.run, kwargs={"stop": self.stop}, daemon=True)

    def __enter__(self) -> IngestWorker:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=60)
        self.runtime.close()


@dataclass(frozen=True)
class Service:
    url: str
    settings: Settings
    model: Checkpoint


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, tiny_model: Checkpoint) -> Iterator[Service]:
    """The API (with an API key, reads open) serving a promoted tiny model, and an ingest worker beside it."""
    data_dir = tmp_path_factory.mktemp("dashboard-var")
    settings = dashboard_settings(data_dir, api_key=API_KEY)
    register_model(settings, tiny_model, promote=True)
    with LiveServer(settings) as server, IngestWorker(settings):
        yield Service(server.url, settings, tiny_model)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium under Playwright; the browser tests skip, saying why, when either is missing.

    Module-scoped: Playwright's sync API keeps an asyncio event loop running in the main thread while it is open,
    and every later test that calls ``asyncio.run`` would fail ("cannot be called from a running event loop")."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing: apt-get install -y chromium (as .ci/run does)")
    playwright_api = pytest.importorskip("playwright.sync_api", reason="Playwright is missing: pip install -e .[dev]")
    with playwright_api.sync_playwright() as p:
        # Debian's build, never a downloaded one; no sandbox because CI runs as root in a container.
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        yield chromium
        chromium.close()


@dataclass
class PageWatch:
    """What a page did wrong: console errors, requests that failed or answered 4xx/5xx."""

    errors: list[str]

    def besides(self, status: int) -> list[str]:
        """The errors other than answers with ``status`` (and the console line Chromium logs for each)."""
        return [e for e in self.errors if not (e.startswith(f"{status} ") or f"status of {status} " in e)]


@pytest.fixture
def page(browser: Any) -> Iterator[tuple[Any, PageWatch]]:
    context = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    page = context.new_page()
    watch = PageWatch([])
    page.on("console", lambda m: watch.errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: watch.errors.append(f"page error: {e}"))
    # ERR_ABORTED is the browser cancelling a page's pending calls as the test navigates away: not a failure.
    page.on(
        "requestfailed",
        lambda r: (
            watch.errors.append(f"failed request {r.url}: {r.failure}") if r.failure != "net::ERR_ABORTED" else None
        ),
    )
    page.on("response", lambda r: watch.errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    page.set_default_timeout(20_000)
    yield page, watch
    context.close()


def save_screenshot(page: Any, name: str) -> Path:
    """A full-page screenshot into the artefact folder."""
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTEFACTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path

"""Screenshots of a running pwm dashboard, for these docs: `python docs/dashboard/capture.py http://127.0.0.1:8000`.

Point it at a `make run` that has promoted a model, so the pictures show what a user sees. It drives Debian's
Chromium (`/usr/bin/chromium`, or `PWM_TEST_CHROMIUM`) through Playwright, as the browser tests do, and writes one
PNG per page at 1280x800 plus the overview at phone width into this folder (or `--out`).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from playwright.sync_api import sync_playwright

from api.dashboard.router import PAGES as DASHBOARD_PAGES

# Every page the dashboard serves, by its template's name.
PAGES = {page.template.removesuffix(".html"): page.path for page in DASHBOARD_PAGES}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url", help="the dashboard's base URL, e.g. http://127.0.0.1:8000")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent, help="folder for the PNGs")
    parser.add_argument("--n", type=int, default=8, help="worlds to sample on the Explore page")
    args = parser.parse_args()
    chromium = os.environ.get("PWM_TEST_CHROMIUM", "/usr/bin/chromium")
    args.out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        tab = browser.new_page(viewport={"width": 1280, "height": 800})
        for name, path in PAGES.items():
            tab.goto(args.url.rstrip("/") + path)
            tab.wait_for_load_state("networkidle")
            if name == "explore":
                tab.select_option("#split", "val")
                tab.wait_for_selector("#state-id option", state="attached")
                # The least-observed stored state: where the model has the most to imagine.
                least = tab.evaluate(
                    "() => [...document.querySelectorAll('#state-id option')]"
                    ".map(o => [parseFloat((o.textContent.match(/\\((\\d+) % seen\\)/) || [0, 101])[1]), o.value])"
                    ".sort((a, b) => a[0] - b[0])[0][1]"
                )
                tab.select_option("#state-id", least)
                tab.fill("#n", str(args.n))
                tab.click("#run")
                tab.wait_for_selector("#download:not([hidden])", timeout=120_000)
            tab.screenshot(path=str(args.out / f"{name}.png"), full_page=True)
            print(f"{name}: {args.out / f'{name}.png'}")
        tab.set_viewport_size({"width": 390, "height": 844})
        tab.goto(args.url.rstrip("/") + "/")
        tab.wait_for_load_state("networkidle")
        tab.screenshot(path=str(args.out / "overview-phone.png"), full_page=True)
        browser.close()


if __name__ == "__main__":
    main()

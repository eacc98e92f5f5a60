"""A screenshot of a `pwm predict` MCAP opened with docs/foxglove-layout.json in Foxglove Studio, for these docs.

`python docs/foxglove/screenshot.py PRED.mcap OUT.png --studio DIR --react DIR [--time ISO]`

Foxglove Studio 1.x's core is published on npm as `@foxglove/studio-base` (MPL-2.0) and ships the app's own
production web build (`assets/index.js`, a UMD bundle that takes React 17 from the page). So no app download and no
build step are needed, only the npm registry:

    npm pack @foxglove/studio-base@1.48.0 && tar xzf foxglove-studio-base-1.48.0.tgz   # -> ./package
    npm install react@17.0.2 react-dom@17.0.2                                         # -> ./node_modules

then `--studio package --react node_modules`. The script serves a small page (the bundle, an in-memory app
configuration and layout store holding the layout as "pwm", the remote-file MCAP source) with the MCAP on a local
HTTP server with Range requests (the remote-file source reads by ranges), opens it in Debian's Chromium
(`/usr/bin/chromium`, or `PWM_TEST_CHROMIUM`) through Playwright with software WebGL, seeks to `--time`, waits
for the panels to draw and writes a 1600x900 PNG.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import os
import re
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

from playwright.sync_api import sync_playwright

LAYOUT = Path(__file__).resolve().parents[1] / "foxglove-layout.json"

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>pwm prediction in Foxglove Studio</title>
<style>html,body,#root{margin:0;height:100%;width:100%;overflow:hidden}</style></head>
<body><div id="root"></div>
<script src="react.production.min.js"></script>
<script src="react-dom.production.min.js"></script>
<script>self["react"] = self.React; self["react-dom"] = self.ReactDOM;</script>
<script src="assets/index.js"></script>
<script src="main.js"></script>
</body></html>
"""

# The Studio 1.x web root, reduced: settings in memory (dark, no telemetry), one layout, MCAP data sources.
MAIN_JS = """(async () => {
  const settings = {colorScheme: "dark", "telemetry.telemetryEnabled": false,
    "telemetry.crashReportingEnabled": false, "ui.open-dialog-startup": false, hideSignInPrompt: true,
    launchPreference: "web", timezone: "UTC"};
  const listeners = new Map();
  const appConfiguration = {
    get: (k) => settings[k],
    set: async (k, v) => { settings[k] = v; (listeners.get(k) || []).forEach((cb) => cb(v)); },
    addChangeListener: (k, cb) => listeners.set(k, [...(listeners.get(k) || []), cb]),
    removeChangeListener: (k, cb) => listeners.set(k, (listeners.get(k) || []).filter((c) => c !== cb)),
  };
  const data = await (await fetch("layout.json")).json();
  const layouts = new Map([["pwm", {id: "pwm", name: "pwm prediction", permission: "CREATOR_WRITE",
    baseline: {data, savedAt: new Date().toISOString()}, working: undefined, syncInfo: undefined}]]);
  const layoutStorage = {
    list: async () => [...layouts.values()],
    get: async (_ns, id) => layouts.get(id),
    put: async (_ns, layout) => { layouts.set(layout.id, layout); return layout; },
    delete: async (_ns, id) => { layouts.delete(id); },
    importLayouts: async () => {},
    migrateUnnamespacedLayouts: async () => {},
  };
  await self.initI18n();
  ReactDOM.render(React.createElement(self.App, {deepLinks: [window.location.href], appConfiguration,
    dataSources: [new self.RemoteDataSourceFactory(), new self.McapLocalDataSourceFactory()], layoutStorage,
    extensionLoaders: [], enableGlobalCss: true, enableLaunchPreferenceScreen: false}),
    document.getElementById("root"));
})().catch((e) => { console.error("boot failed", e); document.body.innerText = "boot failed " + e.stack; });
"""

# A fresh profile's first-run state: no settings tooltips, left sidebar closed.
FIRST_RUN = """
localStorage.setItem("studio.profile-data", JSON.stringify({onboarding: {settingsTooltipShownForPanelTypes: ["3D"]}}));
localStorage.setItem("fox.workspace", JSON.stringify({state: {sidebarItem: null}, version: 0}));
"""


class RangeHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with single byte ranges (``bytes=a-b``, ``a-``, ``-n``)."""

    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, ".wasm": "application/wasm"}
    _remaining: int | None = None

    def end_headers(self) -> None:
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Cache-Control", "no-store")
        super().end_headers()

    def send_head(self) -> Any:
        wanted = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", ""))
        path = self.translate_path(self.path)
        if wanted is None or not os.path.isfile(path) or wanted.groups() == ("", ""):
            return super().send_head()
        size = os.path.getsize(path)
        first, last = wanted.groups()
        start = int(first) if first else max(size - int(last), 0)
        end = min(int(last) if first and last else size - 1, size - 1)
        stream = open(path, "rb")  # noqa: SIM115 (closed by the server after copyfile)
        stream.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", self.guess_type(path))
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self._remaining = end - start + 1
        return stream

    def copyfile(self, source: Any, outputfile: Any) -> None:
        if self._remaining is None:
            super().copyfile(source, outputfile)
            return
        while self._remaining > 0 and (chunk := source.read(min(self._remaining, 1 << 16))):
            outputfile.write(chunk)
            self._remaining -= len(chunk)
        self._remaining = None

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base class's name)
        pass


class QuietServer(http.server.ThreadingHTTPServer):
    def handle_error(self, request: Any, client_address: Any) -> None:
        pass  # the browser drops range connections it no longer needs; nothing to report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mcap", type=Path, help="a pwm predict MCAP")
    parser.add_argument("out", type=Path, help="the PNG to write")
    parser.add_argument("--studio", type=Path, required=True, help="the extracted @foxglove/studio-base package")
    parser.add_argument("--react", type=Path, required=True, help="node_modules holding react and react-dom 17")
    parser.add_argument("--layout", type=Path, default=LAYOUT, help="the layout (default docs/foxglove-layout.json)")
    parser.add_argument("--time", help="ISO time to seek to, e.g. 2023-11-14T22:13:29.75Z (default: the start)")
    parser.add_argument("--wait", type=float, default=25.0, help="seconds to let the panels draw (default 25)")
    args = parser.parse_args()
    chromium = os.environ.get("PWM_TEST_CHROMIUM", "/usr/bin/chromium")
    with tempfile.TemporaryDirectory(prefix="pwm-foxglove-") as tmp:
        www = Path(tmp)
        (www / "index.html").write_text(PAGE)
        (www / "main.js").write_text(MAIN_JS)
        (www / "layout.json").write_text(json.dumps(json.loads(args.layout.read_text())))
        (www / "assets").symlink_to(args.studio.resolve() / "assets")
        for name in ("react", "react-dom"):
            shutil.copy(args.react / name / "umd" / f"{name}.production.min.js", www)
        (www / "pred.mcap").symlink_to(args.mcap.resolve())
        handler = functools.partial(RangeHandler, directory=str(www))
        server = QuietServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        base = f"http://127.0.0.1:{server.server_address[1]}"
        url = f"{base}/index.html?ds=remote-file&ds.url={quote(base + '/pred.mcap', safe='')}&layoutId=pwm"
        if args.time:
            url += f"&time={quote(args.time)}"
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path=chromium,
                    args=["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"],
                )
                page = browser.new_page(viewport={"width": 1600, "height": 900})
                page.add_init_script(FIRST_RUN)
                page.on("pageerror", lambda error: print("page error:", str(error)[:300]))
                page.goto(url, timeout=180_000)
                time.sleep(args.wait)  # software WebGL; the panels draw once the file's index is read
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
                browser.close()
        finally:
            server.shutdown()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""The dashboard's pages and static files, served by the API process itself.

Pages are Jinja2 templates that carry no data: their scripts (``static/*.js``) call the v1 JSON API with the key
the user entered, so the pages stay open under ``api.protect_reads`` while every data call is guarded. Third-party
assets come from installed packages (plotly.js from the ``plotly`` wheel), never from a CDN.

>>> install(app)                                          # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, FastAPI, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.templating import Jinja2Templates

from api.problems import ApiProblem

HERE = Path(__file__).resolve().parent
STATIC_PREFIX = "/static/dashboard/"
_STATIC_DIR = HERE / "static"
_templates = Jinja2Templates(directory=str(HERE / "templates"))


@dataclass(frozen=True)
class Page:
    path: str
    template: str
    title: str


PAGES = (
    Page("/", "overview.html", "Overview"),
    Page("/buffer", "buffer.html", "Replay buffer"),
    Page("/training", "training.html", "Training"),
    Page("/models", "models.html", "Models"),
    Page("/explore", "explore.html", "Explore"),
    Page("/where-next", "where_next.html", "Where next"),
    Page("/upload", "upload.html", "Upload"),
)
PUBLIC_PATHS = frozenset(page.path for page in PAGES)


def plotly_js() -> Path:
    """plotly.min.js as the installed ``plotly`` wheel ships it (its offline bundle)."""
    return Path(str(resources.files("plotly") / "package_data" / "plotly.min.js"))


def _assets() -> dict[str, Path]:
    """Every file the static route may answer with: this package's own, and the vendored-at-install ones."""
    own = {p.name: p for p in _STATIC_DIR.iterdir() if p.is_file() and p.suffix in (".js", ".css", ".svg")}
    return {**own, "plotly.min.js": plotly_js()}


def build_router() -> APIRouter:
    router = APIRouter(include_in_schema=False)
    assets = _assets()

    def page_route(page: Page) -> None:
        async def render(request: Request) -> HTMLResponse:
            return _templates.TemplateResponse(
                request, page.template, {"page": page, "pages": PAGES, "static": STATIC_PREFIX}
            )

        router.add_api_route(page.path, render, methods=["GET"], response_class=HTMLResponse, name=page.template)

    for page in PAGES:
        page_route(page)

    @router.get(STATIC_PREFIX + "{name}")
    async def static(name: Annotated[str, PathParam(max_length=64)]) -> FileResponse:
        path = assets.get(name)
        if path is None:
            raise ApiProblem(404, "not-found", "Not found", f"no dashboard asset {name!r}")
        media = {".js": "text/javascript", ".css": "text/css", ".svg": "image/svg+xml"}[path.suffix]
        return FileResponse(path, media_type=media, headers={"Cache-Control": "public, max-age=3600"})

    return router


def install(app: FastAPI) -> None:
    """Mount the dashboard's pages at ``/`` (``PAGES``) and its assets under ``STATIC_PREFIX``."""
    app.include_router(build_router())

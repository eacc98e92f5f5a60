"""Pure ASGI middlewares: HEAD answered wherever GET is, OPTIONS and the ``Allow`` of a 405 listing every method a
path takes, and the API key on every route but the probes when ``api.protect_reads`` is set. Pure ASGI (no body
buffering), so streamed uploads stay streamed."""

from __future__ import annotations

from starlette.requests import Request
from starlette.routing import Match, Mount
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.keys import key_matches, offered_key
from api.problems import problem_response

PROBES = frozenset({"/healthz", "/readyz"})
METHOD_ORDER = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


class HeadAsGet:
    """HEAD runs the GET route and sends its status and headers (Content-Length included) without the body.

    FastAPI's routes answer only the methods they declare (HEAD is 405 on a GET route); doing it here covers every
    GET route and leaves the OpenAPI document one operation per route."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return
        # A copy: the server's own scope must keep saying HEAD.
        inner = {**scope, "method": "GET"}

        async def send_headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        try:
            await self.app(inner, receive, send_headers_only)
        finally:
            if "route" in inner:  # the request timer labels by the route the router matched
                scope["route"] = inner["route"]


def allowed_methods(scope: Scope) -> list[str]:
    """The methods the app's routes take on this request's path, HEAD wherever GET (see :class:`HeadAsGet`) and
    OPTIONS with any; empty where no route takes the path (a 404, or a mount that answers for itself).

    Each method is tried against each route's public ``matches`` (FULL: this route takes it), which also looks
    inside included routers without relying on how the framework nests them."""
    routes = getattr(getattr(scope.get("app"), "router", None), "routes", ())
    methods = [
        method
        for method in METHOD_ORDER
        if any(
            not isinstance(route, Mount) and route.matches({**scope, "method": method})[0] is Match.FULL
            for route in routes
        )
    ]
    if not methods:
        return []
    if "GET" in methods and "HEAD" not in methods:
        methods.insert(methods.index("GET") + 1, "HEAD")
    if "OPTIONS" not in methods:
        methods.append("OPTIONS")
    return methods


class AllowedMethods:
    """OPTIONS answers 204 with ``Allow`` listing the path's methods, and a 405 carries the same list.

    Starlette's router stops at the first route whose path matches, so on a path with several routes (``/v1/logs``:
    GET lists, POST uploads) its 405 named only that first route's method. The list is built from every route."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if scope["method"] == "OPTIONS":
            allowed = allowed_methods(scope)
            if allowed:
                headers = [(b"allow", ", ".join(allowed).encode("ascii")), (b"content-length", b"0")]
                await send({"type": "http.response.start", "status": 204, "headers": headers})
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                return

        async def full_allow(message: Message) -> None:
            if message["type"] == "http.response.start" and message["status"] == 405:
                allowed = allowed_methods(scope)
                if allowed:
                    headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"allow"]
                    message = {**message, "headers": [*headers, (b"allow", ", ".join(allowed).encode("ascii"))]}
            await send(message)

        await self.app(scope, receive, full_allow)


class ReadGuard:
    """With a key set and ``protect_reads`` on, every request but the probes needs the key (401 problem).

    ``open_paths`` and ``open_prefixes`` name further routes that stay open: the dashboard's pages and static
    files, which hold no data (their data calls go to the guarded API)."""

    def __init__(
        self,
        app: ASGIApp,
        api_key: str | None,
        protect_reads: bool,
        open_paths: frozenset[str] = frozenset(),
        open_prefixes: tuple[str, ...] = (),
    ) -> None:
        self.app = app
        self.expected = api_key if api_key and protect_reads else None
        self.open_paths = PROBES | open_paths
        self.open_prefixes = open_prefixes

    def _open(self, path: str) -> bool:
        return path in self.open_paths or (bool(self.open_prefixes) and path.startswith(self.open_prefixes))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.expected is None or scope["type"] != "http" or self._open(scope["path"]):
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        if key_matches(offered_key(request), self.expected):
            await self.app(scope, receive, send)
            return
        response = problem_response(
            request,
            401,
            "unauthorized",
            "Unauthorized",
            "this server requires the API key on every route but the probes: "
            "'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
            headers={"WWW-Authenticate": 'Bearer realm="pwm"'},
        )
        await response(scope, receive, send)

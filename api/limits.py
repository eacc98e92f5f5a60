"""Request bodies under limits checked before the bytes are held: size by ``Content-Length`` and by counting a
streamed body as it arrives, and JSON nesting depth before any parser recurses into it.

``request.body()`` buffers whatever the client sends before anyone can look at its size, and ``json.loads``
recurses once per nesting level (``[`` * 100000 is a ``RecursionError``, a 500). Both are refused here as 4xx
problems instead.
"""

from __future__ import annotations

import re

import numpy as np
from starlette.requests import Request

from api.problems import ApiProblem

MAX_JSON_DEPTH = 32  # a sampling request nests two levels; the rest is margin, far below Python's recursion limit
_ESCAPE = re.compile(rb"\\.", re.DOTALL)
_STRUCTURE = b'[]{}"'
_DROP_ALL_BUT_STRUCTURE = bytes(b for b in range(256) if b not in _STRUCTURE)
_SCAN_CHUNK = 1 << 20  # bytes of brackets and quotes scanned at a time (bounds the scan's own memory)


def too_large(limit: int) -> ApiProblem:
    return ApiProblem(413, "body-too-large", "Content too large", f"the request body exceeds {limit} bytes")


def declared_length(request: Request) -> int | None:
    """``Content-Length`` as a number (None when absent); a malformed one is a 400."""
    raw = request.headers.get("content-length")
    if raw is None:
        return None
    if not raw.strip().isdigit():
        raise ApiProblem(400, "bad-content-length", "Bad request", f"Content-Length {raw!r} is not a byte count")
    return int(raw)


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refused with 413 as soon as it is known to exceed ``limit``: at once from the declared
    length, else while streaming, before the byte past the limit is kept."""
    declared = declared_length(request)
    if declared is not None and declared > limit:
        raise too_large(limit)
    chunks: list[bytes] = []
    received = 0
    async for chunk in request.stream():
        received += len(chunk)
        if received > limit:
            raise too_large(limit)
        chunks.append(chunk)
    return b"".join(chunks)


def json_depth(body: bytes, stop_above: int = MAX_JSON_DEPTH) -> int:
    """Deepest bracket nesting of a JSON text, brackets inside strings not counted; stops early once past
    ``stop_above``; with no more openers than ``stop_above`` in the whole text, returns ``stop_above`` without
    scanning. Vectorised: escapes are removed (in valid JSON a backslash only occurs in a string and
    escapes the next character), then only brackets and quotes are kept and scanned in chunks."""
    if body.count(b"[") + body.count(b"{") <= stop_above:
        return stop_above  # fewer openers than the limit cannot nest past it (every real request: two or three)
    structure = _ESCAPE.sub(b"", body).translate(None, _DROP_ALL_BUT_STRUCTURE)
    depth = 0
    deepest = 0
    in_string = False
    for start in range(0, len(structure), _SCAN_CHUNK):
        chars = np.frombuffer(structure, dtype=np.uint8, count=min(_SCAN_CHUNK, len(structure) - start), offset=start)
        quotes = chars == ord('"')
        # Inside a string after an odd number of quotes (counting the one carried in from the previous chunk).
        inside = (np.cumsum(quotes) + in_string) % 2 == 1
        outside = ~inside & ~quotes
        steps = np.where(outside & ((chars == ord("[")) | (chars == ord("{"))), 1, 0).astype(np.int32)
        steps -= np.where(outside & ((chars == ord("]")) | (chars == ord("}"))), 1, 0).astype(np.int32)
        levels = np.cumsum(steps, dtype=np.int64) + depth
        if levels.size:
            deepest = max(deepest, int(levels.max()))
            depth = int(levels[-1])
        in_string = bool(inside[-1]) if chars.size else in_string
        if deepest > stop_above:
            break
    return deepest


def check_json_depth(body: bytes, limit: int = MAX_JSON_DEPTH) -> None:
    """422 problem for JSON nested deeper than ``limit``, before a recursive parser sees it."""
    depth = json_depth(body, limit)
    if depth > limit:
        raise ApiProblem(422, "json-too-deep", "JSON nested too deeply", f"the body nests deeper than {limit} levels")

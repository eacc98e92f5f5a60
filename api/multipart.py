"""Upload bodies as a stream of file bytes: a raw body as it comes, or the ``file`` part of a multipart form
parsed incrementally (Starlette's ``request.form()`` would spool the whole file before any check could run)."""

from __future__ import annotations

from collections.abc import AsyncIterator

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

from service.errors import UploadError, UploadTooLargeError

FILE_FIELD = "file"
_FORM_OVERHEAD = 2**20


class RawBody:
    """The request body itself is the file. The name comes from ``Content-Disposition`` or ``X-Filename``."""

    def __init__(self, request: Request, max_bytes: int) -> None:
        self._request = request
        self._max = max_bytes
        _, params = parse_options_header(request.headers.get("content-disposition", ""))
        raw = params.get(b"filename") or request.headers.get("x-filename", "").encode("latin-1", "replace")
        self.filename = raw.decode("utf-8", "replace") or "upload.mcap"

    async def __aiter__(self) -> AsyncIterator[bytes]:
        async for chunk in self._request.stream():
            yield chunk


class MultipartFile:
    """Streams the bytes of the one part named ``file``; other small fields are skipped."""

    def __init__(self, request: Request, boundary: bytes, max_bytes: int) -> None:
        self._request = request
        self._max = max_bytes
        self.filename = "upload.mcap"
        self._out: list[bytes] = []
        self._header_field = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}
        self._in_file = False
        self._file_parts = 0
        self._ended = False
        self._parser = MultipartParser(
            boundary,
            {
                "on_part_begin": self._part_begin,
                "on_header_field": self._on_field,
                "on_header_value": self._on_value,
                "on_header_end": self._header_end,
                "on_headers_finished": self._headers_finished,
                "on_part_data": self._part_data,
                "on_part_end": self._part_end,
                "on_end": self._end,
            },
        )
        self._read = 0

    def _part_begin(self) -> None:
        self._headers = {}
        self._in_file = False

    def _on_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def _on_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def _header_end(self) -> None:
        self._headers[self._header_field.lower()] = self._header_value
        self._header_field = self._header_value = b""

    def _headers_finished(self) -> None:
        _, params = parse_options_header(self._headers.get(b"content-disposition", b""))
        if params.get(b"name") == FILE_FIELD.encode():
            self._file_parts += 1
            if self._file_parts > 1:
                raise UploadError("multipart body holds more than one 'file' part; upload one log per request")
            self._in_file = True
            filename = params.get(b"filename")
            if filename:
                self.filename = filename.decode("utf-8", "replace")

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        if self._in_file:
            self._out.append(data[start:end])

    def _part_end(self) -> None:
        self._in_file = False

    def _end(self) -> None:
        self._ended = True

    async def __aiter__(self) -> AsyncIterator[bytes]:
        async for chunk in self._request.stream():
            self._read += len(chunk)
            # The file itself is capped by the upload store; this bounds the form's other parts and headers.
            if self._read > self._max + _FORM_OVERHEAD:
                raise UploadTooLargeError(f"upload exceeds the {self._max}-byte limit")
            try:
                self._parser.write(chunk)
            except MultipartParseError as exc:
                raise UploadError(f"malformed multipart body: {exc}") from exc
            if self._out:
                out, self._out = self._out, []
                for piece in out:
                    yield piece
        self._parser.finalize()
        if self._file_parts == 0:
            raise UploadError("multipart body has no 'file' part")
        if not self._ended:
            raise UploadError("truncated multipart body: the closing boundary never came")

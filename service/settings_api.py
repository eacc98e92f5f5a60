"""The HTTP front door's settings section (``api.*``), a section of :class:`service.settings.Settings`, which
imports it from here."""

from __future__ import annotations

from pydantic import Field, model_validator

from service.settings_names import Section


class ApiSettings(Section):
    """The HTTP front door."""

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    api_key: str | None = Field(None, description="when set, mutating calls need it")
    allow_open: bool = Field(
        False,
        description="serve on a non-loopback address without an api_key (`pwm serve --allow-open`); off: such a "
        "start is refused, so a deployment never exposes uploads and promotions to its whole network by accident",
    )
    max_samples_per_request: int = Field(64, gt=0)
    max_upload_bytes: int = Field(2 * 2**30, gt=0, description="413 above this")
    max_batch_size: int = Field(64, gt=0, description="samples merged into one forward pass")
    max_batch_wait_ms: float = Field(5.0, ge=0, description="how long a request waits for others to merge")
    model_poll_s: float = Field(2.0, gt=0, description="how often the server looks for a promoted model")
    max_queued_samples: int = Field(
        256,
        gt=0,
        description="samples (not requests) that may wait for the model; a request past it gets 503 with "
        "Retry-After. At least max_samples_per_request",
    )
    sample_deadline_s: float = Field(
        30.0,
        gt=0,
        description="seconds a sampling request may take, queue included; past it: 504 and its work dropped. A "
        "client may lower it (query deadline_s or header X-Deadline-S)",
    )
    max_sample_body_bytes: int = Field(
        64 * 2**20,
        gt=0,
        description="413 for a POST /v1/sample body above this, judged by Content-Length before reading and by "
        "counting a streamed body as it arrives",
    )
    rate_limit_per_key: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="POST /v1/sample requests a second per client (its API key when api_key is set, else its "
        "address), in bursts of up to one second's worth; past it 429 with Retry-After. None: off",
    )
    protect_reads: bool = Field(
        False,
        description="with api_key set, every route but /healthz and /readyz needs the key (reads, /metrics, the "
        "docs); off for the embedded demo, on for deployments",
    )
    max_connections: int = Field(
        1000,
        gt=0,
        description="open connections (or requests in progress) past which a request gets uvicorn's plain-text "
        "503 at once. Connections still sending their headers count too (until header_timeout_s), and connections "
        "past it are still accepted: it bounds work, not sockets",
    )
    keep_alive_s: int = Field(5, gt=0, description="an idle keep-alive connection is closed after this many seconds")
    max_header_bytes: int = Field(
        16 * 2**10,
        gt=0,
        description="bytes buffered of a request head not yet complete; past it 400 and the connection closed "
        "(h11's bound; a head that arrives whole in one read is parsed whatever its size)",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="a connection must send each whole request head within this many seconds of opening (or of its "
        "last response) or it is closed, so slow-header clients cannot hold max_connections",
    )

    readiness_interval_s: float = Field(
        1.0,
        gt=0,
        le=60,
        description="how often the API pings its database for /readyz; the probe answers from the last ping (no "
        "I/O per probe, so it stays fast while sampling keeps the CPU busy) and is not ready once that answer is "
        "older than 3 intervals + 2 s",
    )

    @model_validator(mode="after")
    def _queue_holds_one_request(self) -> ApiSettings:
        if self.max_queued_samples < self.max_samples_per_request:
            raise ValueError(
                f"max_queued_samples ({self.max_queued_samples}) must be at least max_samples_per_request "
                f"({self.max_samples_per_request}): a largest request could never be admitted"
            )
        return self

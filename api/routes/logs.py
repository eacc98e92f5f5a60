"""Drive-log uploads and their ingestion status. The body streams straight into the upload store."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import JSONResponse
from python_multipart.multipart import parse_options_header

from api.deps import ApiKeyDep, ServicesDep
from api.multipart import MultipartFile, RawBody
from api.problems import ApiProblem, problem_responses
from api.schemas import LogList, LogOut, UploadAccepted
from service.uploads import UploadTopics

router = APIRouter(tags=["logs"])

# The same names as replay.queries.LOG_SORT_KEYS and replay.records.LOG_STATUSES (a test keeps them in step).
LogSort = Literal["id", "name", "samples", "size", "created", "status", "split"]
LogStatusName = Literal["queued", "ingesting", "ok", "partial", "too_short", "refused", "failed"]

_RAW_TYPES = ("application/octet-stream", "application/x-mcap", "application/mcap", "")


@router.post(
    "/v1/logs",
    status_code=202,
    summary="Upload an MCAP drive log for ingestion",
    description=(
        "The raw body (`application/octet-stream` or `application/x-mcap`; name in `Content-Disposition` or "
        "`X-Filename`) or a `multipart/form-data` part named `file`. Streamed to disk under a size cap (413 "
        "above it), checked to be a complete MCAP within the decompression limits (415 for other content "
        "types, 422 for bad content; 507 when the server's disk fills, and nothing is kept), stored under its "
        "sha256 and queued for ingestion. The same bytes twice "
        "give the same log id and job id (and keep the first upload's topics). `topic` and `pose_topic` (query "
        "parameters, for both body kinds) name the point-cloud and pose topics the ingestion reads, for a log with "
        "several; a named topic the log lacks, or several cloud topics beside a named pose topic, is a 422 "
        "`invalid-log` problem that lists the log's topics, and nothing is stored. `pwm inspect LOG` lists them."
    ),
    response_model=UploadAccepted,
    responses=problem_responses(401, 413, 415, 422, 503, 507),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "properties": {"file": {"type": "string", "format": "binary"}},
                        "required": ["file"],
                    }
                },
            },
        }
    },
    dependencies=[ApiKeyDep],
)
async def upload_log(
    request: Request,
    services: ServicesDep,
    topic: Annotated[
        str | None,
        Query(min_length=1, max_length=256, description="point-cloud topic to ingest (default: the log's only one)"),
    ] = None,
    pose_topic: Annotated[
        str | None,
        Query(
            min_length=1,
            max_length=256,
            description="pose topic (nav_msgs/Odometry, geometry_msgs/PoseStamped, foxglove.PoseInFrame) to ingest "
            "(default: the log's only one)",
        ),
    ] = None,
) -> JSONResponse:
    intake = services.uploads()
    topics = UploadTopics(topic=topic, pose_topic=pose_topic)
    limit = services.settings.api.max_upload_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit + 2**20:
        raise ApiProblem(413, "upload-too-large", "Upload too large", f"upload exceeds the {limit}-byte limit")
    media, params = parse_options_header(request.headers.get("content-type", ""))
    media_type = media.decode("latin-1").lower()
    if media_type == "multipart/form-data":
        boundary = params.get(b"boundary")
        if not boundary:
            raise ApiProblem(422, "invalid-upload", "Invalid upload", "multipart body without a boundary")
        part = MultipartFile(request, boundary, limit)
        receipt = await intake.accept(part, lambda: part.filename, topics)
    elif media_type in _RAW_TYPES:
        raw = RawBody(request, limit)
        receipt = await intake.accept(raw, raw.filename, topics)
    else:
        raise ApiProblem(
            415,
            "unsupported-media-type",
            "Unsupported media type",
            f"upload an MCAP log as application/octet-stream, application/x-mcap or multipart/form-data, "
            f"not {media_type!r}",
        )
    # The answer is the receipt, field for field, and where to follow the ingestion.
    body = UploadAccepted(**dataclasses.asdict(receipt), status_url=f"/v1/logs/{receipt.log_id}")
    return JSONResponse(body.model_dump(), status_code=202, headers={"Location": body.status_url})


@router.get("/v1/logs", summary="Drive logs and their ingestion status", response_model=LogList)
def list_logs(
    services: ServicesDep,
    limit: Annotated[int, Query(ge=1, le=1000, description="logs per page")] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1, description="logs to skip")] = 0,
    sort: Annotated[
        LogSort, Query(description="order by: id (registration), name, samples, size, created, status or split")
    ] = "id",
    order: Annotated[Literal["asc", "desc"], Query(description="ascending or descending")] = "desc",
    status: Annotated[LogStatusName | None, Query(description="only logs with this status")] = None,
) -> LogList:
    intake = services.uploads()
    page = intake.list(limit=limit, offset=offset, sort=sort, descending=order == "desc", status=status)
    return LogList(items=[LogOut(**dataclasses.asdict(s)) for s in page], total=intake.count(status))


@router.get(
    "/v1/logs/{log_id}",
    summary="One drive log: status, progress, frames, samples, error",
    response_model=LogOut,
    responses=problem_responses(404),
)
def get_log(services: ServicesDep, log_id: Annotated[int, Path(ge=1, le=2**31 - 1, description="log id")]) -> LogOut:
    return LogOut(**dataclasses.asdict(services.uploads().get(log_id)))

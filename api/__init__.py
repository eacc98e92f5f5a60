"""The HTTP front door: the FastAPI app, one router per resource, request/response schemas, RFC 9457 problems,
dependencies and metrics. Holds no business logic: routes validate, call ``service``, and map typed errors."""

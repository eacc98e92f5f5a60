"""Where pwm keeps its bytes (``storage.*``), a section of :class:`service.settings.Settings`, which imports it
from here. Empty ``url``: the local data folder, as before the section existed; ``s3://bucket/prefix``: a bucket,
so API replicas and workers on hosts without a shared disk see the same objects."""

from __future__ import annotations

from pydantic import Field, SecretStr, field_validator

from service.settings_names import Section


class StorageSettings(Section):
    """The object store behind blobs (and, through ``service.runtime.get_store``, everything else kept as bytes)."""

    url: str = Field(
        "",
        description="empty: the local data folder (data_dir); s3://bucket/prefix: an S3-compatible bucket "
        "(PWM_STORAGE__URL)",
    )
    endpoint_url: str | None = Field(
        None,
        description="the S3 endpoint, e.g. http://seaweedfs:8333 or https://minio.example:9000; None: AWS itself",
    )
    access_key_id: str | None = Field(None, description="S3 access key id; None: the client's own chain (AWS_*)")
    secret_access_key: SecretStr | None = Field(None, description="S3 secret access key (never printed or logged)")
    region: str | None = Field(None, description="S3 region; None: us-east-1, which on-premise stores ignore")

    @field_validator("url")
    @classmethod
    def _known_scheme(cls, value: str) -> str:
        value = value.strip()
        if value and not value.startswith(("s3://", "file://")):
            raise ValueError(f"storage.url must be empty, s3://bucket/prefix or file:///path, got {value!r}")
        if value.startswith("s3://") and not value[len("s3://") :].split("/", 1)[0]:
            raise ValueError(f"storage.url {value!r} names no bucket (s3://bucket/prefix)")
        return value

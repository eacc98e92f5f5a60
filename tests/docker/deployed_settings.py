"""What a container started with a given environment would make of it: pwm's own settings loader, run on exactly
that environment (none of the test suite's PWM_* variables), so an unknown name fails here as it would at start."""

from __future__ import annotations

import os
from collections.abc import Mapping

import pytest

from service.settings import Settings, load_settings


def settings_from_env(env: Mapping[str, str], monkeypatch: pytest.MonkeyPatch) -> Settings:
    """The settings ``env`` gives (strict names: an unknown ``PWM_*`` raises ``UnknownSettingError``)."""
    with monkeypatch.context() as patch:
        for name in [n for n in os.environ if n.upper().startswith("PWM_")]:
            patch.delenv(name)
        for name, value in env.items():
            patch.setenv(name, value)
        return load_settings()


def service_link_env(service: str, port: int) -> dict[str, str]:
    """The variables Kubernetes injects into every pod of the namespace for a Service (when service links are on)."""
    prefix = service.upper().replace("-", "_")
    addr, url = "10.96.0.7", f"tcp://10.96.0.7:{port}"
    return {
        f"{prefix}_SERVICE_HOST": addr,
        f"{prefix}_SERVICE_PORT": str(port),
        f"{prefix}_SERVICE_PORT_HTTP": str(port),
        f"{prefix}_PORT": url,
        f"{prefix}_PORT_{port}_TCP": url,
        f"{prefix}_PORT_{port}_TCP_PROTO": "tcp",
        f"{prefix}_PORT_{port}_TCP_PORT": str(port),
        f"{prefix}_PORT_{port}_TCP_ADDR": addr,
    }

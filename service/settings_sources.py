"""Where settings come from besides the environment: the optional YAML config file, named by ``--config`` on the
command line or else by ``PWM_CONFIG``."""

from __future__ import annotations

import os
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import yaml
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource

# The config file named on the command line; outranks PWM_CONFIG, ranks below environment variables. A context
# variable because pydantic-settings builds the sources inside the Settings constructor, out of the caller's reach.
config_file_override: ContextVar[Path | None] = ContextVar("pwm_config_file", default=None)


def chosen_config_file() -> Path | None:
    """The config file in force: the one named on the command line, else ``PWM_CONFIG``, else none."""
    named = config_file_override.get()
    if named is not None:
        return named
    return Path(os.environ["PWM_CONFIG"]) if os.environ.get("PWM_CONFIG") else None


class YamlConfigSource(PydanticBaseSettingsSource):
    """Reads the optional YAML config file named by ``PWM_CONFIG``."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path | None) -> None:
        super().__init__(settings_cls)
        self._data: dict[str, Any] = {}
        if path is not None:
            loaded = yaml.safe_load(path.read_text()) or {}
            if not isinstance(loaded, dict):
                raise ValueError(f"config file {path} must hold a mapping, got {type(loaded).__name__}")
            self._data = loaded

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return self._data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self._data)

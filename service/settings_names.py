"""Strict setting names: every valid dotted key of a settings model, and the refusal of a key that names none.

A misspelt setting that pydantic-settings silently ignored would leave the default in force without anyone knowing,
so an unknown key, in the YAML file or as a ``PWM_*`` environment variable, raises :class:`UnknownSettingError`
naming it and the closest valid one. The functions take the root settings model, so this module does not depend
on :mod:`service.settings`, which calls it.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import get_origin

from pydantic import AliasChoices, BaseModel, ConfigDict, ValidationError
from pydantic.fields import FieldInfo

from service.errors import ServiceError


class Section(BaseModel):
    """A settings section: unknown keys are refused, not ignored."""

    model_config = ConfigDict(extra="forbid")


class UnknownSettingError(ServiceError, ValueError):
    """A key that names no setting (a typo, or a setting that was renamed): start-up stops rather than ignore it."""


# PWM_* environment variables that are not settings: the config file's name, the documented short form of
# api.api_key, and the test suite's and benchmarks' own knobs (tests/conftest.py, benchmarks/).
ENV_PREFIX = "PWM_"
NON_SETTING_ENV = frozenset({"PWM_CONFIG", "PWM_API_KEY"})
NON_SETTING_ENV_PREFIXES = ("PWM_TEST_", "PWM_BENCH_")
# Kubernetes injects service-link variables for every Service of the namespace, so a Service named pwm gives each pod
# PWM_SERVICE_HOST, PWM_SERVICE_PORT[_<port name>], PWM_PORT and PWM_PORT_<n>_<proto>[_PROTO|_PORT|_ADDR]; refusing
# them would stop every such pod. Only these exact forms pass, and PWM_PORT and PWM_PORT_<n>_<proto> only with
# their URL value (tcp://10.0.0.7:8000), so PWM_PORT=9000 meant for PWM_API__PORT is still refused. No setting is
# spelt like them (sections nest with "__").
_SERVICE_LINK = re.compile(r"PWM_SERVICE_(HOST|PORT(_\w+)?)|PWM_PORT_\d+_(TCP|UDP|SCTP)_(PROTO|PORT|ADDR)")
_SERVICE_LINK_URL = re.compile(r"PWM_PORT(_\d+_(TCP|UDP|SCTP))?")
_URL_VALUE = re.compile(r"(tcp|udp|sctp)://\S+", re.IGNORECASE)

_SEE_ALSO = "; see service/settings.py for the settings"


def _section(annotation: object) -> type[BaseModel] | None:
    """The section model a field holds, or None for a plain value."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    return None


def setting_keys(model: type[BaseModel]) -> list[str]:
    """Every valid dotted key (``worldmodel.steps``), sections included (``worldmodel``)."""

    def walk(cls: type[BaseModel], prefix: str) -> Iterator[str]:
        for name, info in cls.model_fields.items():
            key = f"{prefix}{name}"
            yield key
            section = _section(info.annotation)
            if section is not None:
                yield from walk(section, f"{key}.")

    return list(walk(model, ""))


def _closest(key: str, keys: list[str]) -> str | None:
    """The valid key most like ``key``. Where the key's section exists, its last part is matched within that
    section first (``perception.bogus`` must not suggest ``perception``, a prefix of every key there); else, with a
    misspelt section, the whole dotted key (``worldmodle.steps``). Last comes the last part alone, anywhere (a key
    put in the wrong section, ``api.bootstrap_logz`` for ``scheduler.bootstrap_logs``)."""
    section, _, leaf = key.rpartition(".")
    if section == "" or section in keys:
        siblings = {k.rsplit(".", 1)[-1]: k for k in keys if k.rpartition(".")[0] == section}
        found = difflib.get_close_matches(leaf, list(siblings), n=1, cutoff=0.6)
        if found:
            return siblings[found[0]]
    else:
        found = difflib.get_close_matches(key, keys, n=1, cutoff=0.6)
        if found:
            return found[0]
    leaves = {k.rsplit(".", 1)[-1]: k for k in reversed(keys)}  # reversed: the first key with that leaf wins
    near = difflib.get_close_matches(leaf, list(leaves), n=1, cutoff=0.75)
    return leaves[near[0]] if near else None


def _env_name(key: str) -> str:
    return ENV_PREFIX + key.replace(".", "__").upper()


def _field_named(cls: type[BaseModel], name: str) -> FieldInfo | None:
    """The field of ``cls`` that ``name`` sets: by its name or, as pydantic reads it, any of its validation aliases
    (``poses`` for ``perception.odometry``)."""
    for field_name, info in cls.model_fields.items():
        alias = info.validation_alias
        names = alias.choices if isinstance(alias, AliasChoices) else [alias]
        if name == field_name or name in names:
            return info
    return None


def _env_key(variable: str, model: type[BaseModel]) -> str | None:
    """The dotted key a ``PWM_*`` variable sets, or None when it names no setting (case-insensitive, as
    pydantic-settings reads them). Below a field that is not a section (a dict like label_source_weights) any
    deeper part is that value's own key."""
    parts = variable[len(ENV_PREFIX) :].lower().split("__")
    cls = model
    for depth, part in enumerate(parts):
        info = _field_named(cls, part)
        if info is None:
            return None
        section = _section(info.annotation)
        if section is not None:
            cls = section
            continue
        if depth < len(parts) - 1 and get_origin(info.annotation) is not dict:
            return None  # a plain value has no sub-keys
        return ".".join(parts[: depth + 1])
    return ".".join(parts)


def _is_service_link(upper: str, value: str) -> bool:
    return bool(_SERVICE_LINK.fullmatch(upper) or (_SERVICE_LINK_URL.fullmatch(upper) and _URL_VALUE.fullmatch(value)))


def _is_setting_variable(upper: str, value: str) -> bool:
    """Whether a (upper-cased) environment variable is meant as a setting at all."""
    return (
        upper.startswith(ENV_PREFIX)
        and upper not in NON_SETTING_ENV
        and not upper.startswith(NON_SETTING_ENV_PREFIXES)
        and not _is_service_link(upper, value)
    )


def check_environment(environ: Mapping[str, str], model: type[BaseModel]) -> None:
    """Refuse a ``PWM_*`` variable that names no setting of ``model`` (pydantic-settings would ignore it), naming
    the closest valid variable."""
    keys = setting_keys(model)
    for variable in sorted(environ):
        upper = variable.upper()
        if not _is_setting_variable(upper, environ[variable]) or _env_key(upper, model) is not None:
            continue
        wanted = upper[len(ENV_PREFIX) :].lower().replace("__", ".")
        near = _closest(wanted, keys)
        hint = f"; did you mean {_env_name(near)}?" if near else _SEE_ALSO
        raise UnknownSettingError(f"unknown setting {variable} in the environment{hint}")


def unknown_key_error(exc: ValidationError, model: type[BaseModel], config: Path | None) -> UnknownSettingError | None:
    """The first "extra key" error of a validation of ``model``, as an :class:`UnknownSettingError` with the
    closest key; None when the validation failed for another reason."""
    for error in exc.errors():
        if error.get("type") == "extra_forbidden":
            key = ".".join(str(p) for p in error.get("loc", ()))
            near = _closest(key, setting_keys(model))
            where = f" in {config}" if config is not None else ""
            hint = f"; did you mean {near}?" if near else _SEE_ALSO
            return UnknownSettingError(f"unknown setting {key}{where}{hint}")
    return None

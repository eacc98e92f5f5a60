"""Strict settings: a key that names no setting, in the YAML file or the environment, stops start-up with the
closest valid name; variables that are not settings, and the keys of a dict-valued setting, still read."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.settings import Settings, UnknownSettingError, load_settings
from service.settings_names import setting_keys


def test_keys_cover_sections_and_their_fields() -> None:
    keys = setting_keys(Settings)
    assert {"worldmodel", "worldmodel.steps", "worldmodel.augment.max_zoom", "data_dir"} <= set(keys)


def test_a_misspelt_yaml_key_at_depth_names_the_closest(tmp_path: Path) -> None:
    config = tmp_path / "pwm.yaml"
    config.write_text(json.dumps({"worldmodel": {"augment": {"max_zom": 0.1}}}))
    with pytest.raises(
        UnknownSettingError,
        match=r"worldmodel\.augment\.max_zom in .*pwm\.yaml; did you mean "
        r"worldmodel\.augment\.max_zoom\?",
    ):
        load_settings(config, data_dir=tmp_path)


def test_a_key_in_the_wrong_section_is_found_by_its_last_part(tmp_path: Path) -> None:
    config = tmp_path / "pwm.yaml"
    config.write_text(json.dumps({"api": {"bootstrap_logz": 2}}))
    with pytest.raises(UnknownSettingError, match=r"did you mean scheduler\.bootstrap_logs\?"):
        load_settings(config, data_dir=tmp_path)


def test_a_misspelt_variable_names_the_closest_variable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWM_WORLDMODEL__STEPZ", "3")
    with pytest.raises(
        UnknownSettingError,
        match=r"PWM_WORLDMODEL__STEPZ in the environment; did you mean "
        r"PWM_WORLDMODEL__STEPS\?",
    ):
        load_settings(None, data_dir=tmp_path)


def test_variables_that_are_not_settings_and_dict_keys_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWM_BENCH_ANYTHING", "1")
    monkeypatch.setenv("PWM_WORLDMODEL__LABEL_SOURCE_WEIGHTS__LEARNED", "0.5")
    monkeypatch.setenv("PWM_WORLDMODEL__STEPS", "7")
    settings = load_settings(None, data_dir=tmp_path)
    assert settings.worldmodel.steps == 7
    assert settings.worldmodel.label_source_weights["learned"] == 0.5


def test_a_plain_value_has_no_sub_keys(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWM_WORLDMODEL__STEPS__MORE", "7")
    with pytest.raises(UnknownSettingError, match="PWM_WORLDMODEL__STEPS__MORE"):
        load_settings(None, data_dir=tmp_path)

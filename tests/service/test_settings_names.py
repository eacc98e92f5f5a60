"""Setting names: a key that names no setting, in the YAML file or the environment, stops start-up with the
closest valid name; variables that are not settings, and the keys of a dict-valued setting, still read. The
perception settings carry IngestConfig's field names, so the ingestion config is built from them by name; the
older names ``perception.poses`` and ``perception.max_compression_ratio`` still read, in YAML and as variables."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.ingestion import get_ingest_config
from service.settings import Settings, UnknownSettingError, load_settings
from service.settings_names import setting_keys


@pytest.mark.parametrize("key", ["odometry", "poses"])
def test_odometry_reads_under_its_name_and_the_documented_one(tmp_path: Path, key: str) -> None:
    config = tmp_path / "pwm.yaml"
    config.write_text(json.dumps({"data_dir": str(tmp_path), "perception": {key: "log", "max_ratio": 40.0}}))
    settings = load_settings(config)
    assert settings.perception.odometry == "log"
    ingest = get_ingest_config(settings)
    assert (ingest.odometry, ingest.max_ratio) == ("log", 40.0)


def test_the_old_compression_ratio_name_loads_as_the_new_one(tmp_path: Path) -> None:
    values = []
    for key in ("max_ratio", "max_compression_ratio"):
        config = tmp_path / f"{key}.yaml"
        config.write_text(json.dumps({"data_dir": str(tmp_path), "perception": {key: 37.5}}))
        values.append(get_ingest_config(load_settings(config)).max_ratio)
    assert values == [37.5, 37.5]


def test_every_perception_field_a_config_field_of_its_name_is_passed_through(tmp_path: Path) -> None:
    settings = load_settings(None, data_dir=tmp_path)
    ingest = get_ingest_config(settings)
    composed = {"grid_size", "extent_m", "road_labels", "dynamic_labels", "dropped_labels", "extrinsics"}
    for name, value in settings.perception.model_dump().items():
        if name not in composed:
            assert getattr(ingest, name) == value, name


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


def test_a_misspelt_leaf_is_matched_in_its_own_section_not_as_the_section(tmp_path: Path) -> None:
    config = tmp_path / "pwm.yaml"
    config.write_text(json.dumps({"perception": {"bogus": 1, "deskw": True}}))
    with pytest.raises(UnknownSettingError) as refused:
        load_settings(config, data_dir=tmp_path)
    assert "unknown setting perception.bogus" in str(refused.value)
    assert "did you mean" not in str(refused.value)  # nothing is like it: no section offered instead
    config.write_text(json.dumps({"perception": {"deskw": True}}))
    with pytest.raises(UnknownSettingError, match=r"perception\.deskw in .*; did you mean perception\.deskew\?"):
        load_settings(config, data_dir=tmp_path)


def test_a_misspelt_section_is_matched_with_its_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWM_WORLDMODLE__STEPS", "3")
    with pytest.raises(UnknownSettingError, match=r"PWM_WORLDMODLE__STEPS in the environment; did you mean "
                       r"PWM_WORLDMODEL__STEPS\?"):  # fmt: skip
        load_settings(None, data_dir=tmp_path)


def test_variables_named_by_a_settings_alias_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWM_PERCEPTION__POSES", "log")
    monkeypatch.setenv("PWM_PERCEPTION__MAX_COMPRESSION_RATIO", "37.5")
    settings = load_settings(None, data_dir=tmp_path)
    assert (settings.perception.odometry, settings.perception.max_ratio) == ("log", 37.5)


# What Kubernetes injects into every pod of a namespace holding a Service named pwm with a port named http.
SERVICE_LINKS = {
    "PWM_SERVICE_HOST": "10.96.0.7",
    "PWM_SERVICE_PORT": "8000",
    "PWM_SERVICE_PORT_HTTP": "8000",
    "PWM_PORT": "tcp://10.96.0.7:8000",
    "PWM_PORT_8000_TCP": "tcp://10.96.0.7:8000",
    "PWM_PORT_8000_TCP_PROTO": "tcp",
    "PWM_PORT_8000_TCP_PORT": "8000",
    "PWM_PORT_8000_TCP_ADDR": "10.96.0.7",
}


def test_kubernetes_service_links_do_not_stop_start_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name, value in SERVICE_LINKS.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("PWM_API__PORT", "9000")
    assert load_settings(None, data_dir=tmp_path).api.port == 9000


@pytest.mark.parametrize(
    ("name", "value", "hint"),
    [
        ("PWM_WORLDMODEL__STPES", "3", "PWM_WORLDMODEL__STEPS"),
        ("PWM_PORT", "9000", "PWM_API__PORT"),  # a port number, not the service link's URL: meant as a setting
        ("PWM_API__PROT", "9000", "PWM_API__PORT"),
    ],
)
def test_a_misspelt_variable_beside_service_links_is_still_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, value: str, hint: str
) -> None:
    for link, link_value in SERVICE_LINKS.items():
        if link != name:
            monkeypatch.setenv(link, link_value)
    monkeypatch.setenv(name, value)
    with pytest.raises(UnknownSettingError, match=rf"{name} in the environment; did you mean {hint}\?"):
        load_settings(None, data_dir=tmp_path)

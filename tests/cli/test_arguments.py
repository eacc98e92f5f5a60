"""The argument types and declarations the commands share (cli.arguments), and the parser made from each command
module's HELP / DESCRIPTION."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from cli import build_parser, main
from cli.arguments import count, given, non_negative, port, positive_int, positive_metres, request_from


def test_whole_number_types_accept_their_range_and_word_the_rest() -> None:
    assert positive_int("3") == 3
    assert count("0") == 0
    with pytest.raises(argparse.ArgumentTypeError, match="must be a positive integer, got 0"):
        positive_int("0")
    with pytest.raises(argparse.ArgumentTypeError, match="must be a positive integer, got 'x'"):
        positive_int("x")
    with pytest.raises(argparse.ArgumentTypeError, match="must be 0 or more, got -1"):
        count("-1")
    assert port("0") == 0
    with pytest.raises(argparse.ArgumentTypeError, match="0..65535"):
        port("65536")


def test_number_types_refuse_what_is_not_finite() -> None:
    assert positive_metres("2.5") == 2.5
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(argparse.ArgumentTypeError, match="positive distance in metres"):
            positive_metres(bad)
    seconds = non_negative("a number of seconds")
    assert seconds("0") == 0.0
    with pytest.raises(argparse.ArgumentTypeError, match="must be a number of seconds"):
        seconds("soon")
    with pytest.raises(argparse.ArgumentTypeError, match=r"0 or more, finite\), got nan"):
        seconds("nan")


def test_given_keeps_only_the_flags_a_user_gave() -> None:
    assert given(host=None, port=0, api_key="k") == {"port": 0, "api_key": "k"}
    assert given(a=None) == {}


def test_a_service_request_takes_each_field_from_the_flag_of_its_name() -> None:
    from service.predict_log import LiveOptions, PredictOptions
    from service.training import ScoreRequest, TrainRequest

    parser = build_parser()
    args = parser.parse_args(["predict", "d.mcap", "--out", "p.mcap", "--model", "v1", "-n", "4", "--show", "2"])
    live = LiveOptions(port=0)
    assert request_from(PredictOptions, args, live=live) == PredictOptions(
        model="v1", n_samples=4, every_m=5.0, shown_samples=2, seed=0, clouds=False, live=live
    )
    args = parser.parse_args(["evaluate", "--samples", "8", "--max-states", "3", "--seed", "5"])
    assert request_from(ScoreRequest, args) == ScoreRequest(model=None, n_samples=8, max_states=3, seed=5)
    args = parser.parse_args(["train", "--steps", "7", "--init-from", "current"])
    assert request_from(TrainRequest, args) == TrainRequest(steps=7, resume=False, init_from="current")
    with pytest.raises(AttributeError, match="model"):  # a field the command has no flag for: no silent default
        request_from(ScoreRequest, parser.parse_args(["train"]))


def test_every_command_gets_its_help_description_and_json_flag_from_one_place() -> None:
    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert "pseudo-gt" in commands.choices  # module pseudo_gt, named with a dash
    helps = {action.dest: action.help for action in commands._choices_actions}
    assert helps["convert"] == "convert KITTI .bin or PCD scans, or a ROS 1/ROS 2 bag, into an MCAP drive log"
    assert commands.choices["serve"].description.startswith("Run the FastAPI app under uvicorn.")
    upgrade = commands.choices["db"]._actions[-1].choices["upgrade"]
    assert upgrade.parse_args(["--json"]).json is True
    assert upgrade.parse_args([]).handler.__name__ == "run_upgrade"


def test_a_bad_count_is_one_line_and_exit_code_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["pretrain", "--out", str(tmp_path / "run"), "--drives", "0"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("argument --drives: must be a positive integer, got 0")
    assert "\n" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["inspect", "ingest"])
@pytest.mark.parametrize("flag", ["--past-m", "--future-m"])
def test_a_window_of_no_length_is_refused_by_the_parser(
    command: str, flag: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """Found by review: ``pwm inspect LOG --past-m -5`` ended in a ValueError traceback (exit 1)."""
    log = tmp_path / "drive.mcap"
    log.write_bytes(b"")
    for value in ("-5", "0"):
        with pytest.raises(SystemExit) as stop:
            main(["--data-dir", str(tmp_path / "var"), command, str(log), flag, value])
        assert stop.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.endswith(f"argument {flag}: must be a positive distance in metres, got {value}") and "\n" not in err

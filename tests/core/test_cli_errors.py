"""Command-line errors in at most three lines: the error, a did-you-mean, the --help to run."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import QUICKSTART

from dlfd_lightning.core.cli_errors import CommandParser, did_you_mean
from dlfd_lightning.main import main


def _error_lines(args: list[str], capsys: pytest.CaptureFixture[str]) -> list[str]:
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    return capsys.readouterr().err.splitlines()


def test_a_mistyped_flag_of_fit_is_three_lines_with_the_flag_it_meant(capsys: pytest.CaptureFixture[str]) -> None:
    lines = _error_lines(["fit", "--config", QUICKSTART, "--data.source.rooot", "x"], capsys)
    assert lines == [
        "error: unrecognized arguments: --data.source.rooot x",
        "did you mean --data.source.root?",
        "run `python -m dlfd_lightning fit --help` for the options",
    ]


def test_a_missing_config_is_named_in_two_lines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nowhere.yaml"
    lines = _error_lines(["fit", "--config", str(missing)], capsys)
    assert len(lines) == 2 and str(missing) in lines[0] and "does not exist" in lines[0]


def test_the_package_commands_answer_the_same_way(capsys: pytest.CaptureFixture[str]) -> None:
    assert _error_lines(["zoo", "shw"], capsys)[1:] == [
        "did you mean show?",
        "run `python -m dlfd_lightning zoo --help` for the options",
    ]
    lines = _error_lines(["synth", "--out", "x", "--trails", "3"], capsys)
    assert lines[1] == "did you mean --trials?"


def test_a_nested_error_shows_its_cause(capsys: pytest.CaptureFixture[str]) -> None:
    lines = _error_lines(["fit", "--config", QUICKSTART, "--model.init_args.no_such_option", "3"], capsys)
    assert lines[0] == "error: Parser key \"model\": Option 'no_such_option' is not accepted" and len(lines) == 2


def test_did_you_mean_skips_values_and_far_flags() -> None:
    known = ["--data.source.root", "--data.source.views", "--trainer.max_epochs"]
    assert did_you_mean(["--data.source.vews=[a]", "3", "--nothing_like_it"], known) == [
        ("--data.source.vews", "--data.source.views")
    ]


def test_a_subparser_has_the_short_errors_too(capsys: pytest.CaptureFixture[str]) -> None:
    parser = CommandParser(prog="prog")
    parser.add_subparsers(dest="verb").add_parser("go").add_argument("--speed")
    with pytest.raises(SystemExit):
        parser.parse_args(["go", "--sped", "1", "--xyz"])
    assert capsys.readouterr().err.splitlines()[1] == "did you mean --speed?"  # --xyz is like nothing

"""The ``cospace`` command line explains itself: every subcommand has a description, every
option and positional a help text, every ``--help`` prints, and a wrong number of values is a
clean usage error that says what is expected (issue 13)."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest

from cospace.server.cli import build_parser


def _parsers(
    parser: argparse.ArgumentParser, path: str = "cospace"
) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{path} {name}")


PARSERS = dict(_parsers(build_parser()))


def test_the_tree_is_walked() -> None:
    assert {"cospace client move", "cospace serve", "cospace demo", "cospace verify random"} <= set(
        PARSERS
    )


@pytest.mark.parametrize("path", sorted(PARSERS))
def test_every_subcommand_has_a_description_and_every_option_a_help(path: str) -> None:
    parser = PARSERS[path]
    assert parser.description, f"{path}: no description"
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help, f"{path} {name}: no help"


@pytest.mark.parametrize("path", sorted(PARSERS))
def test_every_help_prints(path: str, capsys: pytest.CaptureFixture[str]) -> None:
    argv = path.split()[1:]
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*argv, "--help"])
    assert exc.value.code == 0
    assert "usage: " + path in capsys.readouterr().out


def test_credential_options_name_their_environment_variables() -> None:
    helps = {
        opt: a.help
        for a in PARSERS["cospace client"]._actions
        for opt in a.option_strings
        if a.help is not None
    }
    assert "COSPACE_CREDENTIAL" in helps["--credential"]
    assert "COSPACE_OBSERVER_CREDENTIAL" in helps["--observer-credential"]


@pytest.mark.parametrize("values", [["1", "2"], [], ["1", "2", "3", "4", "5", "6", "7"]])
def test_move_with_a_wrong_count_is_a_usage_error_naming_the_six_values(
    values: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["client", "--arm", "arm1", "move", *values])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: cospace client move" in err
    assert "X Y Z ROLL PITCH YAW" in err
    assert "expected 6 numbers (x y z in mm, roll pitch yaw in deg" in err
    assert f"got {len(values)}" in err


def test_move_takes_six_numbers_with_options_anywhere() -> None:
    parse = build_parser().parse_args
    args = parse(
        ["client", "--arm", "arm1", "move", "--no-wait", "300", "-250", "250", "0", "0", "0"]
    )
    assert args.pose == [300.0, -250.0, 250.0, 0.0, 0.0, 0.0] and args.no_wait
    args = parse(["client", "--arm", "arm1", "move", "-1", "2", "3", "4", "5", "6", "--no-wait"])
    assert args.pose == [-1.0, 2.0, 3.0, 4.0, 5.0, 6.0] and args.no_wait

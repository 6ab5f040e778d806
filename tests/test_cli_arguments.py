"""Every numeric option of every command: a value that is not finite, not a number or out
of its range is one line naming the option and exit 2, before the command runs. The
options are found by walking the parsers, so a new one is checked as it is added (and a
plain `type=float` or `type=int`, which lets nan, inf and negatives through, fails)."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest

from edge.arguments import COUNT, SECONDS, Number, Numbers
from edge.cli import COMMANDS, build_parser


def _options(parser: argparse.ArgumentParser, path: list[str]
             ) -> Iterator[tuple[list[str], argparse.Action]]:
    """(the words that select `parser`, action) for every option, subcommands included."""
    for action in parser._actions:  # noqa: SLF001 (argparse has no public walk)
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for name, sub in action.choices.items():
                yield from _options(sub, [*path, name])
        elif action.option_strings:
            yield path, action


def _all_options() -> list[tuple[list[str], argparse.Action]]:
    found = []
    for command in COMMANDS:
        parser = build_parser(command)
        found.extend((path, action) for path, action in _options(parser, [])
                     if path[:1] == [command] or not path and command == "dbc")
    return found


OPTIONS = _all_options()


def _bad_values(kind: Number | Numbers) -> list[str]:
    if isinstance(kind, Numbers):
        good = ["0"] * kind.count
        return [",".join(good[:-1]), ",".join(["nan", *good[1:]]),
                ",".join([*good[:-1], "inf"]), ",".join(["x", *good[1:]])]
    bad = ["nan", "inf", "-inf", "1e999", "x", ""]
    if kind.whole:
        bad.append("1.5")
    if kind.above is not None:
        bad.append(repr(kind.above))
    if kind.at_least is not None:
        bad.append(repr(kind.at_least - 1))
    if kind.at_most is not None:
        bad.append(repr(kind.at_most * 2 + 1))
    return bad


NUMERIC = [(path, action.option_strings[-1], action.type)
           for path, action in OPTIONS if isinstance(action.type, Number | Numbers)]


def test_every_numeric_option_takes_a_checked_type():
    plain = [(path, action.option_strings) for path, action in OPTIONS
             if action.type in (int, float)]
    assert not plain
    options = {(tuple(path), option) for path, option, _ in NUMERIC}
    # the options known to have taken bad numbers, and every command that has them
    assert {(("record",), "--timeout"), (("record",), "--frames"), (("run",), "--duration"),
            (("calibrate", "stereo"), "--square-m"), (("calibrate",), "--origin"),
            (("simulate",), "--dust"), (("train",), "--resolution")} <= options


@pytest.mark.parametrize("path, option, kind", NUMERIC,
                         ids=[f"{' '.join(path)} {option}" for path, option, _ in NUMERIC])
def test_a_bad_numeric_value_is_one_line_and_exit_2(capsys, path, option, kind):
    parser = build_parser(path[0])
    for value in _bad_values(kind):
        with pytest.raises(SystemExit) as stopped:
            parser.parse_args([*path, f"{option}={value}"])
        assert stopped.value.code == 2, value
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, (value, err)
        assert err[0].startswith(f"edge {' '.join(path)}: argument {option}"), (value, err)


def test_a_bad_log_level_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as stopped:
        build_parser("dbc").parse_args(["--log-level", "loud", "dbc"])
    assert stopped.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert build_parser("dbc").parse_args(["--log-level", "debug", "dbc"]).log_level == "DEBUG"


def test_good_values_pass_with_their_type():
    args = build_parser("record").parse_args(
        ["record", "--frames", "3", "--out", "o", "--timeout", "0.25"])
    assert (args.frames, args.timeout) == (3, 0.25)
    args = build_parser("calibrate").parse_args(
        ["calibrate", "--origin", "0.5,-1,2"])
    assert args.origin == [0.5, -1.0, 2.0]
    assert Number(at_least=0.0, at_most=1.0)("1") == 1.0 and COUNT("1") == 1
    assert SECONDS("1e6") == 1e6


@pytest.mark.parametrize("board", ["99999x6", "9x65", "2x6", "9x2", "9x", "x6", "9*6",
                                   "\u00b2x6", "1e9x6", "-9x6", ""])
def test_a_chessboard_size_out_of_bounds_is_one_line_and_exit_2(capsys, board):
    parser = build_parser("calibrate")
    with pytest.raises(SystemExit) as stopped:
        parser.parse_args(["calibrate", "stereo", "--pairs", "d", "--square-m", "0.03",
                           f"--board={board}"])
    assert stopped.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("edge calibrate stereo: argument --board"), err
    args = parser.parse_args(["calibrate", "stereo", "--pairs", "d", "--square-m", "0.03",
                              "--board", "64X3"])
    assert args.board == (64, 3)

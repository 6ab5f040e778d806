"""The `edge` command: one subcommand per module under `edge.commands`, imported lazily
so that `edge dbc` does not pay for Open3D and `edge devices` works without a config."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from edge import __version__
from edge.arguments import OneLineParser
from edge.errors import CommandError, os_error_line

log = logging.getLogger("edge")

#: subcommand -> (module under edge.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("run", "run the service (systemd unit's ExecStart)"),
    "detect": ("detect", "run one perception pipeline offline on point clouds or recordings"),
    "calibrate": ("calibrate", "register the sensors and write the calibration file"),
    "devices": ("devices", "list the GenICam devices of every GenTL producer"),
    "record": ("record", "record raw frames of the configured sensors"),
    "simulate": ("simulate", "write simulated scenes with ground truth"),
    "train": ("train", "train a model on simulated scenes (the 'train' extra)"),
    "dbc": ("dbc", "print the path of the boom link's DBC file"),
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the `selected` subcommand's module is imported."""
    parser = OneLineParser(prog="edge", description=__doc__)
    parser.add_argument("--version", action="version", version=f"edge {__version__}")
    parser.add_argument("--log-level", default="INFO", type=str.upper,
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        if name != selected:
            sub.add_parser(name, help=help_text)
            continue
        command = importlib.import_module(f"edge.commands.{module}")
        command_parser = sub.add_parser(name, help=help_text, description=command.__doc__)
        command.add_arguments(command_parser)
        command_parser.set_defaults(handler=command.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    selected = next((arg for arg in argv if arg in COMMANDS), None)
    args = build_parser(selected).parse_args(argv)
    logging.basicConfig(
        level=args.log_level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.handler(args) or 0)
    except CommandError as exc:  # ConfigError too
        print(f"edge {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # a file no command foresaw failing
        print(f"edge {args.command}: {os_error_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a bug: still one line, the traceback on request
        log.debug("traceback", exc_info=True)
        print(f"edge {args.command}: internal error: {type(exc).__name__}: {exc} "
              f"(--log-level DEBUG prints the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

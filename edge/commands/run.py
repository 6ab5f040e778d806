"""Run the service: acquire, perceive, plan, and talk to the boom controller until stopped.

Stops cleanly on SIGTERM, SIGINT or after --duration seconds (STOPPING status
on the bus and to systemd, sensors and bus closed) and then exits 0.
"""

from __future__ import annotations

import argparse

from edge.arguments import SECONDS
from edge.config import load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="site config merged over the built-in service.toml")
    parser.add_argument("--duration", metavar="SECONDS", type=SECONDS, default=None,
                        help="stop after this many seconds (default: run until signalled)")
    parser.add_argument("--preload", action="store_true",
                        help="replay sensors decode their recording once at start and hold it "
                             "in memory (config key sensors.NAME.preload)")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    if args.preload:
        from drivers.replay import preloaded

        config = preloaded(config)
    from edge.service.app import App

    return App(config).run(args.duration)

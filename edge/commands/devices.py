"""List every GenICam device of every GenTL producer: vendor, model, serial, access status.

Producers come from --cti (files or directories, ':'-separated) or, without
it, from the directories in GENICAM_GENTL64_PATH. Exit 1 when none is found.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--cti",
        default="",
        help="GenTL producer files or directories, ':'-separated (default: GENICAM_GENTL64_PATH)",
    )


def run(args: argparse.Namespace) -> int:
    from drivers.genicam import NoProducerError, find_producers, list_devices

    try:
        producers = find_producers(args.cti)
    except NoProducerError as exc:
        print(f"edge devices: {exc}", file=sys.stderr)
        return 1
    rows = [("PRODUCER", "VENDOR", "MODEL", "SERIAL", "ACCESS")]
    failed = 0
    for producer in producers:
        try:
            devices = list_devices(producer)
        except NoProducerError as exc:
            print(f"edge devices: {exc}", file=sys.stderr)
            failed += 1
            continue
        rows.extend((producer.name, d.vendor, d.model, d.serial, d.access) for d in devices)
    if failed == len(producers):
        return 1
    widths = [max(len(row[column]) for row in rows) for column in range(len(rows[0]))]
    for row in rows:
        print(
            "  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip()
        )
    print(f"{len(rows) - 1} device(s) on {len(producers) - failed} producer(s)")
    return 0

"""Print the absolute path of the boom link's DBC file (package data), e.g. for
`python -m cantools decode $(edge dbc) < can.log`; or print/refresh the vendor document's
message table, E2E example and bus load generated from it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--markdown", action="store_true",
                       help="print the generated block of docs/boom-link.md instead of the path")
    group.add_argument("--write-doc", type=Path, metavar="FILE",
                       help="rewrite the generated block of FILE (docs/boom-link.md)")
    group.add_argument("--check-doc", type=Path, metavar="FILE",
                       help="exit 1 when the generated block of FILE differs from the DBC")


def run(args: argparse.Namespace) -> int:
    from edge.boomlink import codec, vendor_doc

    if args.markdown:
        print(vendor_doc.generated_section())
        return 0
    doc_path: Path | None = args.write_doc or args.check_doc
    if doc_path is None:
        print(codec.dbc_path())
        return 0
    try:
        old = doc_path.read_text(encoding="utf-8")
        new = vendor_doc.render(old)
    except (OSError, ValueError) as exc:
        print(f"edge dbc: {doc_path}: {exc}", file=sys.stderr)
        return 1
    if args.check_doc:
        if new != old:
            print(f"edge dbc: {doc_path}: generated block is out of date "
                  f"(run `edge dbc --write-doc {doc_path}`)", file=sys.stderr)
            return 1
        return 0
    if new != old:
        doc_path.write_text(new, encoding="utf-8")
    return 0

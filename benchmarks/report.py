"""A benchmark's figures file: ``--json FILE [--overwrite]``, checked before the timings and written atomically."""

from __future__ import annotations

import argparse
import json

from cvmrdesc.files import atomic_file, check_output


def add_json_arguments(parser: argparse.ArgumentParser) -> None:
    """``--json FILE`` and ``--overwrite``."""
    parser.add_argument("--json", help="write every figure here")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")


def check_json(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Refuse an existing ``--json`` without ``--overwrite`` (or an unwritable one), before any timing."""
    if args.json:
        try:
            check_output(args.json, overwrite=args.overwrite)
        except OSError as error:
            parser.error(f"--json: {error}")


def write_json(args: argparse.Namespace, report: dict) -> None:
    """Write ``report`` to ``--json``, if given, and say so once it is in place."""
    if args.json:
        with atomic_file(args.json, overwrite=args.overwrite) as partial:
            partial.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")

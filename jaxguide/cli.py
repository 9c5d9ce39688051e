"""The ``jaxguide`` console script.

Subcommands:
  jaxguide params [--preset tactical|reckless]   print the parameter table
"""

from __future__ import annotations

import argparse
import sys


def _cmd_params(args) -> int:
    from jaxguide.params import preset, table, validate

    p = validate(preset(args.preset))
    print(f"jaxguide parameters, preset {args.preset!r}")
    print(table(p))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jaxguide", description="Tactical coverage guidance for quadcopters (JAX).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("params", help="print the parameter table of a preset")
    pp.add_argument("--preset", choices=["tactical", "reckless"], default="tactical")
    pp.set_defaults(func=_cmd_params)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:  # the library's named errors: one clear line, non-zero exit
        print(f"jaxguide {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""The ``busmap`` command line: one program, one subcommand per stage.

Subcommands are registered as ``busmap.commands`` entry points (see pyproject.toml), each a
function that adds its parser to the subparsers and sets ``func``. Errors that are the
user's to fix (:class:`~acquisition.errors.BusmapError`) print one line and exit 2.
"""
from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from acquisition import __version__
from acquisition.errors import BusmapError
from acquisition.threads import limit_blas_threads

# Before any command module imports numpy (acquisition/threads.py says why).
limit_blas_threads()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="busmap",
        description="J1939 bus recordings to calibrated simulator tables.",
    )
    parser.add_argument("--version", action="version", version=f"busmap {__version__}")
    parser.add_argument("--config", default=None,
                        help="pipeline.toml to take settings from (default: the nearest one "
                             "in this folder or above)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for ep in sorted(entry_points(group="busmap.commands"), key=lambda e: e.name):
        try:
            register = ep.load()
        except (ImportError, AttributeError) as err:
            # A broken plugin must not take the other commands down with it.
            print(f"busmap: command '{ep.name}' is unavailable: {err}", file=sys.stderr)
            continue
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except BusmapError as err:
        print(f"busmap: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("busmap: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())

"""`pmu-emulator`: the command line.

Each subcommand lives in the module that owns it; this file only dispatches.
"""

from __future__ import annotations

import argparse
import sys

from pmu_emulator import __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pmu-emulator",
        description="The WSCC 9-bus system simulated and streamed as a real-time IEEE C37.118 PMU.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from pmu_emulator import replay, reproduce, server, simulate

    server.register(sub)
    simulate.register(sub)
    replay.register(sub)
    reproduce.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

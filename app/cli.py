"""``wand-teleop``: the command line.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``. Modules are imported lazily so ``wand-teleop export`` does not pay for viser.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "serve": (
        "app.console.server",
        "run the console: viser view, API and control loop on one session",
    ),
    "simulate": (
        "app.pilot.simulate",
        "run the whole protocol with simulated participants, headless",
    ),
    "replay": (
        "app.pilot.replay",
        "re-run a recorded hand stream through a mapping on the simulated arm, into a new study "
        "database",
    ),
    "sweep": (
        "app.sweep.run",
        "run every combination of a design's varied parameters with simulated participants, on "
        "Dask, and write the sweep report",
    ),
    "report": ("app.analysis.report", "write the paper's metrics, statistics and figures as HTML"),
    "export": ("app.data.export", "write the study database as tidy CSV or Parquet tables"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported (all of them when it is None)."""
    parser = argparse.ArgumentParser(prog="wand-teleop", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text, description=help_text)
        if command in (None, name):
            module = importlib.import_module(module_name)
            module.add_arguments(sub_parser)
            sub_parser.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if a in SUBCOMMANDS), "")
    args = build_parser(command).parse_args(argv)
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

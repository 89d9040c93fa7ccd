"""``edgenav profile``: the seven variants on the same test episodes, measured navigation and
emulated Orin cost side by side (the paper's Table 1), with a results folder and a report.

    edgenav profile                                  # what `make demo` runs
    edgenav profile --json                           # one JSON object (see the README)
    edgenav profile --episodes 300 --seeds 11,12,13 --workers 2
    edgenav profile --profile jetson-orin-nx-16gb --power-mode 25W --cpu-load 0.7
    edgenav profile --resume                         # finish a killed run, same numbers
    edgenav profile --scheduler tcp://10.0.0.5:8786  # fan out to a Dask cluster

Every step's exit layer (the agent's own decision) is priced on the target architecture and on
the nano LAM that navigated. Results: results/<run-id>/ (episodes/steps Parquet, summary CSV
and JSON, plots, report.md and a self-contained report.html).
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from edgenav.profile.options import add_arguments

    p = sub.add_parser(
        "profile",
        help="the main job: every variant, navigation + Orin cost",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edgenav.profile.options import run_command
    from edgenav.profile.sweeps import PROFILE

    return run_command(PROFILE, args)

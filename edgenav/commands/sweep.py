"""``edgenav sweep NAME``: one of the paper's studies through the profile's machinery (same
options, same results folder layout), as a table and a plot.

    edgenav sweep tau
    edgenav sweep stress --episodes 20
    edgenav sweep profiles --json
"""

from __future__ import annotations

import argparse

SWEEP_EPISODES = 25  # per seed and cell: sweeps run many cells


def register(sub: argparse._SubParsersAction) -> None:
    from edgenav.profile.options import add_arguments
    from edgenav.profile.sweeps import SWEEPS

    lines = [f"  {s.name:<10} {s.help} {s.cost}" for s in SWEEPS]
    p = sub.add_parser(
        "sweep",
        help="the paper's studies: " + ", ".join(SWEEPS.names()),
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1] + "\nsweeps:\n" + "\n".join(lines),
    )
    p.add_argument("name", choices=SWEEPS.names(), help="which study")
    add_arguments(p, episodes=SWEEP_EPISODES)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edgenav.profile.options import run_command
    from edgenav.profile.sweeps import SWEEPS

    study = SWEEPS.get(args.name)
    return run_command(study, args, sweep=study.name)

"""``backstep reproduce-paper``: the paper's comparison on the built-in rig."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from backstep.commands._common import say_for

#: The runs need 5 periods of the 30 Hz sine and the start-up transient.
MIN_DURATION_S = 0.2
#: 13 runs of 5,000 samples per second each: a bound on the memory and the wait.
MAX_DURATION_S = 60.0
#: Noise seeds of the "beyond the paper" table: a bound on the wait.
MAX_BEYOND_SEEDS = 20


def robust_tuner() -> Any:
    """``tuning.tune`` with the robust scenarios, as ``backstep.paper.Tuner`` wants it."""
    from tuning import TuningOptions, tune

    def tuner(rig: Any, controller: Any, reference: Any, initial_state: tuple[float, ...]) -> Any:
        # The robust default (its scenarios follow the controller's design model) and the
        # stability margin.
        res = tune(rig, controller, reference, TuningOptions(), initial_state=initial_state)
        return controller.with_gains(res.gains, res.schedule)

    return tuner


def cmd_reproduce_paper(args: argparse.Namespace) -> int:
    from backstep.io import atomic_directory, guard_outputs

    guard_outputs({}, {}, folders={"-o": args.output}, force=args.force)
    if not (math.isfinite(args.duration_s) and MIN_DURATION_S < args.duration_s <= MAX_DURATION_S):
        raise ValueError(f"--duration-s: expected more than {MIN_DURATION_S} s (5 periods and a"
                         f" transient) and at most {MAX_DURATION_S:g} s, got {args.duration_s}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o {out}: exists and is not a directory")
    if not 1 <= args.beyond_seeds <= MAX_BEYOND_SEEDS:
        raise ValueError(f"--beyond-seeds: expected 1..{MAX_BEYOND_SEEDS}, got {args.beyond_seeds}")
    from backstep.paper import reproduce  # python-control, SciPy: after the argument checks

    with atomic_directory(out) as tmp:
        summary = reproduce(tmp, duration_s=args.duration_s, progress=say_for(args),
                            beyond_seeds=args.beyond_seeds,
                            tuner=robust_tuner() if args.beyond_tuned else None)
    if not args.quiet:
        print((out / "results.md").read_text())
        print(f"wrote {out}/results.md, results.json and {len(list(out.glob('*.png')))} figures"
              f" in {summary['wall_time_s']:.1f} s")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("reproduce-paper",
                       help="reproduce the paper's comparison on the validation plant")
    p.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="output folder (new, empty, or one backstep wrote)")
    p.add_argument("--duration-s", type=float, default=0.5, help="simulated time per run in s")
    p.add_argument("--beyond-seeds", type=int, default=5,
                   help="noise seeds of the 'beyond the paper' table (mean and spread)")
    p.add_argument("--beyond-tuned", action=argparse.BooleanOptionalAction, default=True,
                   help="add the best structure with robust-tuned gains (and the stability"
                        " margin) to the 'beyond the paper' table (tunes inside the job)")
    p.set_defaults(func=cmd_reproduce_paper)

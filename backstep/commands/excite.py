"""``backstep excite``: a safe excitation experiment for ``identify`` (and running it).

``simulate EXC.json --plant validation --log LOG.csv`` dispatches here
(:func:`simulate_experiment`): the experiment on a plant, written as the log ``identify``
reads.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from backstep.commands._common import check_output, check_samples, say_for

__all__ = ["register", "cmd_excite", "simulate_if_experiment", "simulate_experiment"]


def cmd_excite(args: argparse.Namespace) -> int:
    import numpy as np

    from backstep.io import guard_outputs, load_rig, load_specimen, write_atomic

    guard_outputs({"-o": args.output, "--csv": args.csv},
                  {"--rig": args.rig, "--specimen": args.specimen})
    out = check_output(args.output, "-o", (".json",))
    csv_out = check_output(args.csv, "--csv", (".csv",))
    assert out is not None
    rig = load_rig(args.rig)
    specimen = load_specimen(args.specimen, rig) if args.specimen else None
    if np.isfinite(args.duration_s) and args.duration_s > 0:  # else ExcitationOptions says why
        check_samples("--duration-s", args.duration_s, rig.limits.sample_rate_Hz)
    from backstep.excitation import ExcitationOptions, design_experiment  # SciPy: after the files

    try:
        options = ExcitationOptions(duration_s=args.duration_s, seed=args.seed,
                                    target_pressure_fraction=args.pressure_fraction,
                                    max_command_fraction=args.command_fraction)
    except ValueError as exc:
        flag = {"duration_s": "--duration-s", "seed": "--seed",
                "target_pressure_fraction": "--pressure-fraction",
                "max_command_fraction": "--command-fraction"}
        msg = str(exc)
        for field, name in flag.items():
            msg = msg.replace(f"ExcitationOptions.{field}", name)
        raise ValueError(msg) from None
    say = say_for(args)
    if say:
        say(f"designing the experiment on {args.rig} (PI loop, multisine, dither; simulating"
            f" the rig's own plant to set the dither)")
    exp = design_experiment(rig, options, specimen)
    from backstep.io import atomic_paths

    with atomic_paths(out, csv_out) as (out_tmp, csv_tmp):  # both files or none
        assert out_tmp is not None
        write_atomic(out_tmp, json.dumps(exp.to_dict(), indent=2, allow_nan=False) + "\n")
        if csv_tmp is not None:
            write_atomic(csv_tmp, exp.csv())
    if not args.quiet:
        c, r, d, p = exp.controller, exp.reference, exp.dither, exp.predicted
        print(f"PI loop: kp {c.kp_V_per_m:.4g} V/m, ki {c.ki_V_per_m_s:.4g} V/(m s); gain margin"
              f" {exp.margins['gain_margin_dB']:.3g} dB, phase margin"
              f" {exp.margins['phase_margin_deg']:.3g} deg, crossover {exp.margins['crossover_Hz']:.3g} Hz")
        print(f"reference: {len(r.frequencies_Hz)} tones {min(r.frequencies_Hz):g}-"
              f"{max(r.frequencies_Hz):g} Hz around {1e3 * r.mid_m:.4g} mm, at most"
              f" {1e3 * r.low_m:.4g}..{1e3 * r.high_m:.4g} mm")
        rms = float(np.sqrt(np.sum(np.square(d.amplitudes_V)) / 2))
        print(f"dither: {len(d.frequencies_Hz)} tones {min(d.frequencies_Hz):g}-"
              f"{max(d.frequencies_Hz):g} Hz, {rms:.3g} V RMS")
        print(f"predicted on the rig's own plant ({exp.duration_s:g} s): max |u|"
              f" {p['max_abs_command_V']:.3g} V (limit {rig.limits.u_max_V:g} V), position"
              f" {1e3 * p['position_min_m']:.4g}..{1e3 * p['position_max_m']:.4g} mm, max |P_L|"
              f" {100 * p['max_abs_pressure_fraction']:.3g} % of P_s, spool"
              f" {p['spool_min']:.3g}..{p['spool_max']:.3g}, {100 * p['high_band_fraction']:.3g} %"
              f" of the command's power above 150 Hz")
        print(f"excites: {exp.excites}")
        print(f"wrote {out}" + (f" and {csv_out}" if csv_out else ""))
    return 0


def simulate_if_experiment(args: argparse.Namespace) -> int | None:
    """For ``simulate``: run an experiment file (and return the exit status), or None for a
    design file (which must not be given ``--log``)."""
    if _looks_like_experiment(args.design):
        from backstep.excitation import is_experiment_file  # SciPy: only for an experiment

        if is_experiment_file(args.design):
            return simulate_experiment(args)
    if getattr(args, "log", None):
        raise ValueError(f"--log: only for an experiment file (backstep excite); {args.design}"
                         f" is not one")
    return None


def _looks_like_experiment(path: str) -> bool:
    """A cheap first test for :func:`backstep.excitation.is_experiment_file` (which loads
    SciPy): a ``.json`` file that mentions the experiment schema. A design file's errors
    are then found without that import (issue 21: errors in <= 0.5 s)."""
    from pathlib import Path

    p = Path(path)
    try:
        return p.suffix.lower() == ".json" and p.is_file() and b"backstep.experiment/" in \
            p.read_bytes()
    except OSError:
        return False


def simulate_experiment(args: argparse.Namespace) -> int:
    """``simulate EXC.json --log LOG.csv``: run an experiment file and write its log."""
    import numpy as np

    from backstep.excitation import load_experiment, run_experiment
    from backstep.identification.log import write_log

    if not args.log:
        raise ValueError(f"{args.design}: an experiment file; --log LOG.csv is needed to write"
                         f" its log")
    for flag in ("metrics_json", "plot"):
        if getattr(args, flag, None):
            raise ValueError(f"--{flag.replace('_', '-')}: not available for an experiment file"
                             f" ({args.design}); use --log")
    if args.delay:
        raise ValueError("--delay: not available for an experiment file")
    from backstep.io import guard_outputs

    guard_outputs({"--log": args.log}, {"EXC.json": args.design})
    log_out = check_output(args.log, "--log", (".csv",))
    assert log_out is not None
    exp = load_experiment(args.design)
    duration = exp.duration_s if args.duration_s is None else args.duration_s
    if not (np.isfinite(duration) and 0 < duration <= 60):
        raise ValueError(f"--duration-s: expected a duration in (0, 60] s, got {duration:g}")
    check_samples("--duration-s", duration, exp.rig.limits.sample_rate_Hz)
    noisy = args.plant != "model" if args.noise is None else args.noise
    say = say_for(args)
    if say:
        say(f"running {args.design} on the {args.plant} plant for {duration:g} s")
    log = run_experiment(exp, plant=args.plant, noise=noisy, duration_s=duration)
    write_log(log_out, log)
    if not args.quiet:
        print(f"{args.design} on the {args.plant} plant, {duration:g} s"
              f"{', noise and quantisation' if noisy else ''}: max |u|"
              f" {np.max(np.abs(log.command_V)):.3g} V, position"
              f" {1e3 * log.position_m.min():.4g}..{1e3 * log.position_m.max():.4g} mm, |P_L| up"
              f" to {1e-6 * np.max(np.abs(log.pressure_Pa)):.3g} MPa")
        print(f"wrote {log_out} ({log.n_samples} samples)")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("excite", help="design a safe excitation experiment for identify")
    p.add_argument("--rig", default="paper", help="'paper' or a RIG.toml")
    p.add_argument("--specimen", metavar="SPECIMEN.json",
                   help="the specimen the rig holds (default: the paper's Case 1 curve)")
    p.add_argument("--duration-s", type=float, default=2.0, help="experiment length")
    p.add_argument("--pressure-fraction", type=float, default=0.3,
                   help="aim for max |P_L| at this fraction of P_s")
    p.add_argument("--command-fraction", type=float, default=0.5,
                   help="keep |u| below this fraction of u_max")
    p.add_argument("--seed", type=int, default=0, help="seed of the random phases")
    p.add_argument("-o", "--output", required=True, metavar="EXC.json")
    p.add_argument("--csv", metavar="EXC.csv", help="the profile: time_s, reference_m, dither_V")
    p.set_defaults(func=cmd_excite)

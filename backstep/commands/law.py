"""``backstep law``: derive and print the backstepping law for a rig and specimen."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from backstep.errors import CLIError

#: Beyond this the Eq. 31 coefficients (products of four gains) lose all meaning.
MAX_GAIN_PER_S = 1e6


def _rig(spec: str) -> Any:
    from backstep.io import load_rig

    return load_rig(spec)


def _parse_gains(text: str) -> np.ndarray:
    try:
        g = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise CLIError(f"--gains: expected four comma-separated numbers, got {text!r}") from None
    if g.size != 4 or not np.all(np.isfinite(g)) or np.any(g <= 0):
        raise CLIError(f"--gains: expected four positive numbers C1..C4, got {text!r}")
    if np.any(g > MAX_GAIN_PER_S):
        raise CLIError(f"--gains: expected gains up to {MAX_GAIN_PER_S:g} 1/s (far beyond what a"
                       f" sampled loop can use), got {text!r}")
    return g


def cmd_law(args: argparse.Namespace) -> int:
    from backstep.law import error_matrix, hydraulic_law
    from backstep.rig import coefficients
    from backstep.specimen import paper_case

    rig = _rig(args.rig)
    if args.specimen.startswith("case"):
        try:
            specimen = paper_case(int(args.specimen[4:]), rig)
        except ValueError:
            raise CLIError(f"--specimen: expected case1, case2, case3 or a SPECIMEN.json, got "
                           f"{args.specimen!r}") from None
    else:
        from backstep.io import load_specimen

        specimen = load_specimen(args.specimen, rig)
    C = _parse_gains(args.gains)
    p = rig.parameter_vector()
    law = hydraulic_law(specimen, force_feedback=args.force_feedback)
    a = coefficients(p)
    beta = law.feedforward_coefficients(C, p)
    eig = np.linalg.eigvals(error_matrix(C))
    g = a["a3"] * a["a5"] * a["a7"]
    out = [
        f"backstepping law for rig '{rig.name}', specimen {specimen.kind}"
        f"{' with force feedback' if law.force_feedback else ''}, n = {law.n}",
        f"gains C = ({', '.join(f'{c:g}' for c in C)}) 1/s",
        "Eq. 5 coefficients: " + ", ".join(f"{k} = {float(v):.5g}" for k, v in a.items()),
        "Eq. 31 feedforward, a3*a5*a7*u = ... + sum beta_k y_r^(k-1):",
    ]
    for k, b in enumerate(beta, start=1):
        out.append(f"  beta{k} = {b:.6g}   (u per y_r^({k - 1}): {b / g:.6g} V s^{k - 1}/m)")
    out.append("Eq. 29 eigenvalues: " + ", ".join(f"{complex(e):.5g}" for e in eig))
    out.append(f"operation count of u: {law.operations}")
    yr = np.array([1.3e-3, 0.0942, 0.0, -3.35e3, 0.0])
    x = np.array([1.25e-3, 0.09, float(specimen.evaluate(np.array([1.25e-3]))[0][0]) / p[2], 0.02])
    extra = [float(specimen.evaluate(np.array([x[0]]))[0][0])] if law.n_w else []
    res = law.function(x, yr, C, p, *extra)
    out.append(
        "sample state x = (1.25 mm, 0.09 m/s, phi/A, 0.02), y_r = 30 Hz sine at mid-stroke:"
    )
    out.append(f"  u = {float(res[0]):.6g} V  (feedforward {float(res[3]):.6g} V,"
               f" feedback {float(res[4]):.6g} V)")
    out.append("  z = (" + ", ".join(f"{float(v):.4g}" for v in np.asarray(res[1]).ravel()) + ")")
    print("\n".join(out))
    return 0


def register(sub: Any) -> None:
    p_law = sub.add_parser("law", help="derive and print the backstepping law for a rig")
    p_law.add_argument("--rig", default="paper", help="'paper' or a RIG.toml")
    p_law.add_argument("--specimen", default="case1",
                       help="case1|case2|case3 (the paper's fits) or a SPECIMEN.json")
    p_law.add_argument("--gains", default="900,1000,1000,1000", help="C1,C2,C3,C4 in 1/s")
    p_law.add_argument("--force-feedback", action="store_true",
                       help="replace phi(x1) by the measured load-cell force")
    p_law.set_defaults(func=cmd_law)

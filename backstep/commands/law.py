"""``backstep law``: derive and print the backstepping law for a rig and specimen."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from backstep.errors import CLIError

if TYPE_CHECKING:
    import numpy as np


def _rig(spec: str) -> Any:
    from backstep.io import load_rig

    return load_rig(spec)


def _parse_gains(text: str | None, names: tuple[str, ...]) -> np.ndarray | None:
    import numpy as np

    from backstep.controller import MAX_GAIN_PER_S

    if text is None:
        return None
    n = len(names)
    try:
        g = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise CLIError(f"--gains: expected {n} comma-separated numbers {','.join(names)}, got"
                       f" {text!r}") from None
    if g.size != n or not np.all(np.isfinite(g)) or np.any(g <= 0):
        raise CLIError(f"--gains: expected {n} positive numbers {','.join(names)} (1/s), got"
                       f" {text!r}")
    if np.any(g > MAX_GAIN_PER_S):
        raise CLIError(f"--gains: expected gains up to {MAX_GAIN_PER_S:g} 1/s (far beyond what a"
                       f" sampled loop can use), got {text!r}")
    return g


def cmd_law(args: argparse.Namespace) -> int:
    import numpy as np

    from backstep.commands._controller_args import controller_from_args
    from backstep.law import error_matrix
    from backstep.models import input_gain_report
    from backstep.rig import RIG_PARAMETERS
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
    ctrl = controller_from_args(args, rig, specimen)
    st = ctrl.structure
    gains = _parse_gains(args.gains, st.gain_names)
    if gains is not None:
        ctrl = ctrl.with_gains(gains)
    C = ctrl.gain_vector()
    p = ctrl.parameters(rig)
    law = ctrl.law
    beta = law.feedforward_coefficients(C, p)
    eig = np.linalg.eigvals(error_matrix(C))
    out = [
        f"backstepping law for rig '{rig.name}', specimen {specimen.kind}: {ctrl.describe()};"
        f" chain of n = {law.n} states",
        f"gains {', '.join(st.gain_names)} = ({', '.join(f'{c:g}' for c in C)}) 1/s",
        "design-model parameters: " + ", ".join(
            f"{n} = {v:.5g} {RIG_PARAMETERS[n][2]}" for n, v in zip(st.parameter_names, p,
                                                                     strict=True)),
        "Eq. 31 feedforward: u = u_fb(x) + sum beta_k y_r^(k-1) / g, scaled so that the last"
        " beta is 1:",
    ]
    for k, b in enumerate(beta, start=1):
        out.append(f"  beta{k} = {b:.6g}")
    out.append(f"Eq. 29 eigenvalues ({law.n} x {law.n}): "
               + ", ".join(f"{complex(e):.5g}" for e in eig))
    out.append(f"operation count of u: {law.operations}")
    report = input_gain_report(law, rig, p)
    out.append(f"input gains dz(i+1)/dx(i+1) over the envelope: {report.message}")
    yr = np.array([1.3e-3, 0.0942, 0.0, -3.35e3, 0.0])
    x = np.array([1.25e-3, 0.09, float(specimen.evaluate(np.array([1.25e-3]))[0][0])
                  / rig.actuator.area_m2, 0.02])
    x_chain = np.r_[0.0, x] if law.integral else x
    extra = [float(specimen.evaluate(np.array([x[0]]))[0][0])] if law.n_w else []
    res = law.function(x_chain, yr, C, p, *extra)
    out.append(
        "sample state x = (1.25 mm, 0.09 m/s, phi/A, 0.02)"
        + (", xi = 0" if law.integral else "") + ", y_r = 30 Hz sine at mid-stroke:"
    )
    out.append(f"  u = {float(res[0]):.6g} V  (feedforward {float(res[3]):.6g} V,"
               f" feedback {float(res[4]):.6g} V)")
    out.append("  z = (" + ", ".join(f"{float(v):.4g}" for v in np.asarray(res[1]).ravel()) + ")")
    print("\n".join(out))
    return 0


def register(sub: Any) -> None:
    from backstep.commands._controller_args import add_controller_arguments

    p_law = sub.add_parser("law", help="derive and print the backstepping law for a rig")
    p_law.add_argument("--rig", default="paper", help="'paper' or a RIG.toml")
    p_law.add_argument("--specimen", default="case1",
                       help="case1|case2|case3 (the paper's fits) or a SPECIMEN.json")
    p_law.add_argument("--gains", default=None,
                       help="C1,C2,C3,C4 in 1/s (C0 first with --integral); default the"
                            " paper's 900,1000,1000,1000 (and C0 300)")
    add_controller_arguments(p_law, integral_default=True, estimator_default="spool")
    p_law.set_defaults(func=cmd_law)

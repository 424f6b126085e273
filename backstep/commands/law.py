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


def _output_and_slope(ctrl: Any, x: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """The design model's output y = h(x) at ``x`` and dy/dx1 (by AD)."""
    import casadi as ca

    model, spec, mode = ctrl.model, ctrl.specimen, ctrl.mode
    pm = ca.DM(p[:len(model.parameter_names)])
    x1 = ca.SX.sym("x1")
    if mode.kind == "displacement":
        return float(x[0]), 1.0
    if mode.name == "force-pressure":
        # A P_L; at the sample state (at rest) it carries the piston force, slope phi_s'.
        y = model.piston_force(spec, pm)(x1)
        return float(rig_area(ctrl, p) * x[2]), float(
            ca.Function("s", [x1], [ca.jacobian(y, x1)])(x[0]))
    if mode.kind == "force":
        y = model.piston_force(spec, pm)(x1)
    else:
        gauge = p[ctrl.structure.parameter_names.index("extensometer_gauge_length_m")]
        y = model.specimen_deformation(x1, pm, spec) / gauge
    f = ca.Function("y", [x1], [y, ca.jacobian(y, x1)])
    v, d = f(x[0])
    return float(v), float(d)


def rig_area(ctrl: Any, p: np.ndarray) -> float:
    return float(p[ctrl.structure.parameter_names.index("area_m2")])


def cmd_law(args: argparse.Namespace) -> int:
    import numpy as np

    from backstep.commands._controller_args import controller_from_args
    from backstep.law import error_matrix, input_gain_report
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
    mode = ctrl.mode
    if mode.kind != "displacement":
        out.append(f"output y = h(x): {mode.describe()}; relative degree {law.relative_degree},"
                   f" the chain starts at x{law.chain_start + 1}"
                   + (f"; x1..x{law.chain_start} are zero dynamics" if law.chain_start else ""))
    # Force and strain laws use the specimen model's stiffness: check them where it is known.
    report = input_gain_report(law, rig, p, position_range_m=None if mode.kind == "displacement"
                               else specimen.valid_range_m)
    where = "" if mode.kind == "displacement" else " (positions over the specimen's valid range)"
    out.append(f"input gains dz(i+1)/dx(i+1) over the envelope{where}: {report.message}")
    x = np.array([1.25e-3, 0.09, float(specimen.evaluate(np.array([1.25e-3]))[0][0])
                  / rig.actuator.area_m2, 0.02])
    # A 30 Hz sine of the output through the sample state: its value there, amplitude the
    # output's slope times 0.5 mm (the paper's test in displacement control).
    y0, slope = _output_and_slope(ctrl, x, p)
    om = 2 * np.pi * 30.0
    amp = 0.5e-3 * slope
    yr = np.array([y0, amp * om, 0.0, -amp * om**3, 0.0])[:law.n_ref]
    x_law = np.asarray(law.to_law_state(x, p)).ravel() if law.to_law_state is not None else x
    w: Any = np.asarray(law.sensors(x_law, p)).ravel() if law.n_w and law.sensors is not None \
        else []
    x_chain = np.r_[0.0, x_law] if law.integral else x_law
    extra = [w] if law.n_w else []
    res = law.function(x_chain, yr, C, p, *extra)
    out.append(
        "sample state x = (1.25 mm, 0.09 m/s, phi/A, 0.02)"
        + (", xi = 0" if law.integral else "")
        + f", y_r = a 30 Hz sine through it ({y0:.4g} {mode.si_unit}):"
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

"""``backstep export-c``: the design's controller as C99 for the DSP."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def cmd_export_c(args: Any) -> int:
    from backstep.design import load_design
    from backstep.export import export_c
    from backstep.io import guard_outputs

    guard_outputs({}, {"DESIGN.json": args.design}, folders={"-o": args.output}, force=args.force)
    design = load_design(args.design)
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o {out}: exists and is not a directory")
    cyclic = None
    if args.cyclic is not None:
        from backstep.cyclic import CyclicOptions

        cyclic = CyclicOptions(method=args.cyclic.replace("-", "_"))
    exp = export_c(design, out, precision=args.precision, prefix=args.prefix, cyclic=cyclic)
    if not args.quiet:
        m = exp.manifest
        sa = m["static_analysis"]
        print(f"wrote {len(exp.files)} files to {out} ({args.precision}, prefix {args.prefix}):"
              f" {', '.join(exp.files)}")
        ops = m["operation_counts"]
        print("arithmetic operations per call: "
              + ", ".join(f"{name} {count:,}" for name, count in ops.items()))
        if "cyclic" in m:
            cy = m["cyclic"]
            stab = cy["stability"]
            print(f"cyclic compensation ({args.cyclic}): {args.prefix}_cyclic.[ch], learning memory"
                  f" {len(cy['learned'])} coefficients, state {cy['state_real_bytes']} bytes of"
                  f" reals" + ("" if stab is None else
                               f"; learning stability rho = {stab['spectral_radius_model']:.3g}"
                               f" (design model), {stab['spectral_radius_margin']:.3g} (margin"
                               f" loop), must be < 1"))
        if sa.get("available"):
            misra = sa.get("misra", {})
            print(f"cppcheck: {sa['cppcheck']['findings']} finding(s); MISRA add-on:"
                  f" {misra.get('findings', 'n/a')} finding(s) (reported, not claimed compliant)")
        else:
            print(f"static analysis skipped: {sa.get('note', 'cppcheck not available')}"
                  f" (install cppcheck for the cppcheck_*.txt reports)")
        print(f"build and self-check: make -C {out} check")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("export-c", help="export the design's controller as C99 for a DSP")
    p.add_argument("design", metavar="DESIGN.json")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--precision", choices=("float32", "float64"), default="float64")
    p.add_argument("--prefix", default="bs", help="C identifier prefix (default bs)")
    p.add_argument("--cyclic", choices=("amplitude-phase", "learning", "both"), default=None,
                   help="also export the cyclic pre-compensator (<prefix>_cyclic.[ch], checked"
                        " by make check; docs/cyclic.md)")
    p.set_defaults(func=cmd_export_c)

"""flexmpc impulse: the paper's Section 4.1 study, nonlinear vs linearized impulse response."""
from __future__ import annotations

import sys

import numpy as np

from flexmpc_ros.commands._common import (
    add_plant_arguments,
    emit_json,
    perturbations_from_args,
    plant_params_from_args,
)
from flexmpc_ros.model.kinematics import DeadPointError

HELP = "torque pulse on the crank from rest: nonlinear and linearized responses side by side"


def add_arguments(p) -> None:
    p.add_argument("--torque", type=float, default=5.0, metavar="NM", help="pulse torque [N m]")
    p.add_argument("--width", type=float, default=3e-3, metavar="S",
                   help="pulse width [s], a multiple of 1 ms")
    p.add_argument("--duration", type=float, default=2.0, metavar="S", help="simulated time [s]")
    p.add_argument("--q0", type=float, default=0.0, metavar="RAD", help="initial crank angle")
    p.add_argument("--perturb", nargs="*", metavar="NAME=FACTOR", default=[],
                   help="scale plant parameters (both models), e.g. m=1.3 L1=0.8")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="write the comparison plot")
    add_plant_arguments(p)
    p.set_defaults(_parser=p)


def run(args) -> int:
    from flexmpc_ros.sim.studies import impulse_response

    parser = args._parser
    params = plant_params_from_args(args, parser)
    factors = perturbations_from_args(args.perturb, parser)
    if factors:
        params = params.scaled(**factors)
    if not (np.isfinite(args.torque) and np.isfinite(args.duration) and args.duration > 0):
        parser.error("--torque and --duration must be finite, --duration positive")
    try:
        res = impulse_response(params, args.torque, args.width, args.duration, args.q0)
    except (ValueError, DeadPointError) as exc:
        if isinstance(exc, DeadPointError):
            print(f"flexmpc impulse: {exc}", file=sys.stderr)
            return 1
        parser.error(str(exc))
    err = res.errors()
    if args.plot:
        from flexmpc_ros.analysis.plots import plot_series

        t = res.t_s
        plot_series(
            [
                {"ylabel": "q [deg]", "lines": [
                    ("nonlinear", t, np.rad2deg(res.q_nonlinear)),
                    ("linearized", t, np.rad2deg(res.q_linear))]},
                {"ylabel": "q error [% of travel]", "logy": True,
                 "lines": [("|q_nl - q_lin| / |q_nl - q0|", t[10:],
                            100 * np.abs(res.q_nonlinear - res.q_linear)[10:]
                            / np.maximum(np.abs(res.q_nonlinear - res.q_nonlinear[0])[10:],
                                         1e-12))]},
                {"ylabel": "u10_local [mm]",
                 "lines": [("nonlinear", t, 1e3 * res.u10_nonlinear),
                           ("linearized", t, 1e3 * res.u10_linear)]},
            ],
            args.plot,
            title=f"{args.torque:g} N m for {args.width * 1e3:g} ms from q0 = {args.q0:g} rad",
        )
    if args.json:
        out = {
            "torque_nm": args.torque, "width_s": args.width, "duration_s": args.duration,
            "q0_rad": args.q0, "perturb": factors, "errors": err,
            "t": res.t_s, "q_nonlinear": res.q_nonlinear, "q_linear": res.q_linear,
            "u10_nonlinear": res.u10_nonlinear, "u10_linear": res.u10_linear,
        }
        out.update({k: v for k, v in err.items() if k != "by_travel"})
        emit_json(out)
        return 0
    print(f"impulse {args.torque:g} N m x {args.width * 1e3:g} ms from q0 = {args.q0:g} rad, "
          f"{args.duration:g} s")
    print(f"  crank travel: {err['q_travel_final_deg']:.1f} deg at the end")
    w40 = err["q_err_pct_max_within_40deg"]
    print(f"  q error: max {err['q_err_max_rad']:.3e} rad; "
          f"{'n/a' if w40 is None else f'{w40:.3f} %'} of the angle travelled (within 40 deg); "
          f"{err['q_err_pct_final']:.3f} % at the end")
    print(f"  u10_local: peak {err['u10_peak_mm']:.3f} mm, "
          f"error max {err['u10_err_max_mm']:.3f} mm "
          f"({err['u10_err_pct_of_peak']:.1f} % of the peak)")
    for b in err["by_travel"]:
        print(f"    travel {b['from_deg']:2d}-{b['to_deg']:2d} deg: "
              f"q error <= {b['q_err_pct_max']:.3f} %,"
              f" u10 error <= {b['u10_err_pct_of_peak_max']:.1f} % of peak")
    return 0

"""``nnctl stability``: stability bounds of the force controllers (thesis 7.9 and 8.2).

    nnctl stability impedance --m M --b B --ke KE --lam LAM [--eta ETA] [--realisation R] [--json]
    nnctl stability nonlinear-impedance --k K --ke KE --fd FD --dxe DXE [--m M] [--b B] [--json]

Exit status: 0 when the analysis ran and (if a verdict was asked for) the setting is stable,
1 when the verdict is unstable / not tracking, 2 on bad input (named ConfigError).
See docs/stability.md for the derivations.
"""
from __future__ import annotations

import json

from firmware_py.errors import ConfigError, check_finite, check_positive, check_range


def _num(field):
    """argparse type that defers validation to ConfigError (named field, exit 2)."""
    return lambda s: s


def _fmt(v, digits=6):
    if v is None:
        return "unbounded"
    return f"{v:.{digits}g}"


def register(subparsers) -> None:
    from nnctl.names import IMPEDANCE_IMPLEMENTED as IMPLEMENTED
    from nnctl.names import IMPEDANCE_REALISATIONS as REALISATIONS

    p = subparsers.add_parser(
        "stability", help="stability bounds of the force controllers (thesis 7.9, 8.2)",
        description="Stability bounds as code: the Taylor bound and the exact discrete-time "
        "stability interval of the robust adaptive impedance controller (8.2), and the "
        "equilibria of the nonlinear impedance controller (7.9). See docs/stability.md.")
    sub = p.add_subparsers(dest="stability_command", required=True, metavar="ANALYSIS")

    imp = sub.add_parser(
        "impedance", help="robust adaptive impedance: bounds on the Omega update rate eta",
        description="Taylor bound (8.32), exact eta* of each sampled realisation, inner-loop "
        "limits and, with --eta, the spectral radius and a verdict (exit 1 if unstable).")
    imp.add_argument("--m", required=True, type=_num("m"), help="target inertia m (kg)")
    imp.add_argument("--b", required=True, type=_num("b"), help="target damping b (N s/m)")
    imp.add_argument("--ke", required=True, type=_num("ke"), help="environment stiffness (N/m)")
    imp.add_argument("--lam", required=True, type=_num("lam"),
                     help="sample period lambda = Omega update period (s)")
    imp.add_argument("--eta", type=_num("eta"), default=None, help="update rate to check")
    imp.add_argument("--realisation", default=IMPLEMENTED, choices=REALISATIONS,
                     help=f"realisation the verdict refers to (default {IMPLEMENTED}, what "
                     "the executive runs)")
    imp.add_argument("--json", action="store_true", help="print JSON")
    imp.set_defaults(func=_cmd_impedance)

    nl = sub.add_parser(
        "nonlinear-impedance", help="nonlinear impedance: equilibria, stability, verdict",
        description="Equilibria f_e = f_d and f_e = k_eff*dxe of (7.76), their local "
        "stability, the bifurcation at dxe = fd/k_eff and the contact condition dxe > -fd/k. "
        "Exit 1 unless f_e = f_d is reached and stable.")
    nl.add_argument("--k", required=True, type=_num("k"), help="impedance stiffness k (N/m)")
    nl.add_argument("--ke", required=True, type=_num("ke"), help="environment stiffness (N/m)")
    nl.add_argument("--fd", required=True, type=_num("fd"), help="desired force f_d > 0 (N)")
    nl.add_argument("--dxe", required=True, type=_num("dxe"),
                    help="error of the wall estimate, x'_e - x_e (m, > 0 = inside the wall)")
    nl.add_argument("--m", type=_num("m"), default="1.0", help="impedance mass (default 1)")
    nl.add_argument("--b", type=_num("b"), default="200.0",
                    help="impedance damping (default 200); stability only needs b/m > 0")
    nl.add_argument("--json", action="store_true", help="print JSON")
    nl.set_defaults(func=_cmd_nonlinear)


def _cmd_impedance(args) -> int:
    from firmware_py.stability.impedance import impedance_report, REALISATIONS, IMPLEMENTED

    m = check_range("m", args.m, 1e-9, 1e9, lo_open=False)
    b = check_range("b", args.b, 1e-9, 1e12)
    ke = check_range("ke", args.ke, 1e-9, 1e12)
    lam = check_range("lam", args.lam, 1e-9, 1e3)
    eta = None if args.eta is None else check_range("eta", args.eta, 1e-15, 1e9)
    # the analysis is numerically sound for the dimensionless p = b lam / m and a = ke lam / b
    # in [1e-6, 1e6] (the thesis's settings: p ~ 0.2, a ~ 0.5); outside, a named error
    for name, v, what in (("b", b * lam / m, "p = b*lam/m"), ("ke", ke * lam / b, "a = ke*lam/b")):
        if not 1e-6 <= v <= 1e6:
            raise ConfigError(name, getattr(args, name), f"a value giving {what} in [1e-06, "
                              f"1e+06] (here {v:.3g})")
    try:
        rep = impedance_report(m, b, ke, lam, eta, args.realisation)
    except (ArithmeticError, ValueError) as exc:
        raise ConfigError("m, b, ke, lam", [m, b, ke, lam], "parameters the stability analysis "
                          f"can evaluate ({exc.__class__.__name__}: {exc})") from None
    if args.json:
        print(json.dumps(rep, indent=2, allow_nan=False))
    else:
        d = rep["dimensionless"]
        print(f"Robust adaptive impedance (thesis 8.2): m={m:g} b={b:g} ke={ke:g} lam={lam:g}")
        print(f"  dimensionless: p = b*lam/m = {d['p']:.6g}, a = ke*lam/b = {d['a']:.6g}")
        print(f"  Taylor bound (8.32), analytic for the cubic (8.29): 0 < eta < "
              f"{rep['taylor_bound']:.6g}")
        print(f"  thesis 8.2.5 expression b/(ke*lam) = {rep['thesis_b_over_ke_lam']:.6g} "
              f"(not a stability bound)")
        hs = rep["half_sample_bound"]
        print("  closed-form sufficient bound (Taylor with half-sample ZOH corrections): "
              + ", ".join(f"{r} {hs[r]:.6g}" for r in REALISATIONS))
        print("  exact discrete-time stability interval 0 < eta < eta* (spectral radius):")
        for r in REALISATIONS:
            es = rep["exact"][r]
            inner = rep["inner_loop"][r]
            tag = "  <- what the executive runs" if r == IMPLEMENTED else ""
            if es == 0.0 and not inner["stable"]:
                txt = "none (unstable for every eta: inner loop unstable)"
            else:
                txt = f"eta* = {_fmt(es)}"
            print(f"    {r:<21s} {txt}{tag}")
        print("  inner impedance loop alone (eta = 0):")
        for r in REALISATIONS:
            inner = rep["inner_loop"][r]
            st = "stable" if inner["stable"] else "UNSTABLE"
            if inner["ke_max"] is None:
                lim = "no limit on ke"
            elif inner["ke_max"] == 0.0:
                lim = (f"unstable for every ke: b*lam/m = {d['p']:.6g} >= 2 "
                       f"(needs m > b*lam/2 = {b * lam / 2:.6g})")
            else:
                lim = f"needs ke < {_fmt(inner['ke_max'])} (ke*lam/b < {_fmt(inner['a_max'])})"
                if r == "sampled_impedance":
                    lim += f" and m > b*lam/2 = {b * lam / 2:.6g}"
            print(f"    {r:<21s} {st}; {lim}")
        if eta is not None:
            print(f"  eta = {eta:g}:")
            for r in REALISATIONS:
                rho = rep["rho_by_realisation"][r]
                mark = "  (verdict)" if r == rep["realisation"] else ""
                print(f"    {r:<21s} rho = {rho:.6g} -> "
                      f"{'stable' if rho < 1 else 'UNSTABLE'}{mark}")
            print(f"  verdict ({rep['realisation']}): "
                  f"{'STABLE' if rep['stable'] else 'UNSTABLE'}")
    if eta is not None and not rep["stable"]:
        return 1
    return 0


def _cmd_nonlinear(args) -> int:
    from firmware_py.stability.nonlinear import analyse

    k = check_positive("k", args.k)
    ke = check_positive("ke", args.ke)
    fd = check_positive("fd", args.fd)
    dxe = check_finite("dxe", args.dxe)
    m = check_positive("m", args.m)
    b = check_positive("b", args.b)
    v = analyse(k, ke, fd, dxe, m, b)
    if args.json:
        d = v.as_dict()
        d["params"] = {"k": k, "ke": ke, "fd": fd, "dxe": dxe, "m": m, "b": b}
        print(json.dumps(d, indent=2, allow_nan=False, default=float))
    else:
        print(f"Nonlinear impedance (thesis 7.9): k={k:g} ke={ke:g} fd={fd:g} dxe={dxe:g} "
              f"(m={m:g}, b={b:g})")
        print(f"  k_eff = k*ke/(k+ke) = {v.k_eff:.6g}")
        print(f"  contact condition dxe > -fd/k = {v.contact_bound:.6g}: "
              f"{'met' if v.contact else 'NOT met'}")
        print(f"  bifurcation at dxe = fd/k_eff = {v.bifurcation_dxe:.6g} "
              f"(user-checkable bound fd/k = {v.user_bound:.6g})")
        for e in v.equilibria:
            feas = "contact force" if e.feasible else "not a contact force"
            st = "stable" if e.stable else "unstable"
            print(f"  equilibrium {e.name}: f = {e.force:.6g} ({feas}), g' = {e.stiffness:.6g}"
                  f" -> {st if e.feasible else '-'}")
        print(f"  verdict: {v.verdict}: {v.explanation}")
    return 0 if v.ok else 1

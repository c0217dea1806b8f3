"""Loop options: one controller on the paper's loop and on harder loops, side by side.

For one benchmark case and one controller (by default the paper's case C1,
``first_order_000018``, with its balanced IMC gains), the step response and the
control signal on:

* the paper's loop (S2);
* an actuator that saturates (``--u-max``, default 1.2 r/K: 20 % above the
  steady-state input), with conditional-integration anti-windup and without;
* a step load disturbance on the plant input (``--load-size`` in units of r/K, at
  ``--load-time`` s);
* measurement noise on the controlled output (``--noise-std``, in units of r).

All the loops run in one ``jaxsim.simulate_trajectories`` call per configuration and
are scored by ``jaxsim.evaluate``; the PNG shows y(t) and u(t) of each with its IAE,
overshoot and settling time, and the script prints the same numbers as a table.

Examples::

    python examples/loop_options.py                                 # C1, loop_options.png
    python examples/loop_options.py --case second_order_000014 --out c3.png
    python examples/loop_options.py --gains init --u-max 1.1
    python examples/loop_options.py --sim-time 400 --n-samples 4001   # fast check
"""

from __future__ import annotations

from jaxsim.host import use_host_devices

# Before jax is imported: one host device per core and whole loops compiled.
use_host_devices()

import argparse
import dataclasses
import math
import sys

DEFAULT_CASE = "first_order_000018"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python examples/loop_options.py", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--case", default=DEFAULT_CASE,
                   help="case_id in benchmark/data/evaluation_cases.csv")
    p.add_argument("--gains", choices=("imc", "init"), default="imc",
                   help="the case's balanced IMC controller or its (perturbed) initial one")
    p.add_argument("--u-max", type=float, default=1.2,
                   help="actuator upper limit in units of the steady-state input r/K (> 1)")
    p.add_argument("--load-time", type=float, default=None,
                   help="time of the load step, s (default: half the horizon)")
    p.add_argument("--load-size", type=float, default=-0.3,
                   help="load step on the plant input in units of r/K")
    p.add_argument("--noise-std", type=float, default=0.01,
                   help="measurement noise standard deviation in units of r")
    p.add_argument("--seed", type=int, default=0, help="seed of the measurement noise")
    p.add_argument("--sim-time", type=float, default=4000.0, help="horizon, s (paper: 4000)")
    p.add_argument("--n-samples", type=int, default=40001, help="samples per response (paper: 40001)")
    p.add_argument("--out", default="loop_options.png", help="output PNG path")
    p.add_argument("--dpi", type=int, default=120, help="PNG resolution")
    a = p.parse_args(argv)
    if not (a.u_max > 1 and math.isfinite(a.u_max)):
        p.error(f"--u-max must be a finite number > 1 (units of r/K), got {a.u_max}")
    if not (a.noise_std >= 0 and math.isfinite(a.noise_std)):
        p.error(f"--noise-std must be a finite number >= 0, got {a.noise_std}")
    if not math.isfinite(a.load_size):
        p.error(f"--load-size must be finite, got {a.load_size}")
    if a.load_time is not None and not (0 <= a.load_time < a.sim_time):
        p.error(f"--load-time must lie in [0, --sim-time), got {a.load_time}")
    return a


def loop_configs(args) -> list[tuple[str, object]]:
    """(label, SimConfig) of every loop shown: the paper's, then one option each."""
    import jaxsim

    base = jaxsim.SimConfig(sim_time=args.sim_time, n_samples=args.n_samples)
    load_time = args.sim_time / 2 if args.load_time is None else args.load_time
    # Limits and load in units of the steady-state input r/K (relative=True).
    limits = {"u_min": 0.0, "u_max": args.u_max, "relative": True}
    return [
        ("paper loop (S2)", base),
        (f"u in [0, {args.u_max:g} r/K], anti-windup",
         dataclasses.replace(base, actuator=jaxsim.Actuator(**limits, anti_windup="clamp"))),
        (f"u in [0, {args.u_max:g} r/K], no anti-windup",
         dataclasses.replace(base, actuator=jaxsim.Actuator(**limits, anti_windup="none"))),
        (f"load {args.load_size:+g} r/K at {load_time:g} s",
         dataclasses.replace(base, load=jaxsim.LoadDisturbance(load_time, args.load_size,
                                                               relative=True))),
        (f"measurement noise {args.noise_std:g} r",
         dataclasses.replace(base, noise=jaxsim.MeasurementNoise(args.noise_std * base.setpoint,
                                                                 seed=args.seed))),
    ]


def run(args):
    """Simulate and score every loop; returns (case, gains, [(label, trajectory, metrics)])."""
    import jaxsim
    from benchmark.cases import columns, load_cases

    cases = [c for c in load_cases("evaluation") if c.case_id == args.case]
    if not cases:
        raise SystemExit(f"--case: no case_id {args.case!r} in the evaluation pool")
    col = columns(cases, gains=args.gains)
    names = ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
    results = []
    for label, sim in loop_configs(args):
        tr = jaxsim.simulate_trajectories(*(col[c] for c in names), config=sim, decimate=10)
        m = jaxsim.evaluate(*(col[c] for c in names), config=jaxsim.EvalConfig(sim=sim))
        results.append((label, tr, {key: m[key][0] for key in
                                    ("iae", "overshoot_pct", "settling_time", "control_rms",
                                     "success")}))
    return cases[0], tuple(float(col[g][0]) for g in ("kp", "ki", "kd")), results


def plot(case, gains, results, path: str, dpi: int) -> None:
    """y(t) of every loop on one panel; u(t) of the noise-free loops on a second and of
    the noisy loop on a third (its derivative term amplifies the noise: Kd/dt x std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_y, ax_u, ax_n) = plt.subplots(3, 1, figsize=(10, 9), sharex=True,
                                           gridspec_kw={"height_ratios": [3, 2, 1.3]})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, tr, m) in enumerate(results):
        noisy, paper = label.startswith("measurement noise"), i == 0
        # The paper's loop dashed on top (the load loop follows it until the load).
        style = ({"color": "k", "ls": "--", "lw": 1.0, "zorder": 3} if paper else
                 {"color": colors[i], "lw": 0.8 if noisy else 1.2, "zorder": 1 if noisy else 2})
        settle = "unsettled" if math.isnan(m["settling_time"]) else f"Ts {m['settling_time']:.0f} s"
        ax_y.plot(tr.time, tr.y[0], **style,
                  label=f"{label}: IAE {m['iae']:.1f}, Mp {m['overshoot_pct']:.1f} %, {settle}")
        (ax_n if noisy else ax_u).plot(tr.time, tr.u[0], **({**style, "lw": 0.6} if noisy else style))
    ax_y.axhline(1.0, color="0.5", lw=0.6, ls="--")
    ax_y.set_ylabel("y (process output)")
    ax_y.legend(fontsize=8, loc="lower right")
    ax_u.set_ylabel("u (actuator output)")
    ax_n.set_ylabel("u, noisy loop")
    ax_n.set_xlabel("time, s")
    kp, ki, kd = gains
    fig.suptitle(f"{case.case_id}: {case.process_text()}\n"
                 f"Kp {kp:.4g}, Ki {ki:.4g}, Kd {kd:.4g}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # float64, as the paper
    case, gains, results = run(args)
    print(f"{case.case_id} ({args.gains} gains Kp {gains[0]:.4g}, Ki {gains[1]:.4g}, "
          f"Kd {gains[2]:.4g}), {args.sim_time:g} s / {args.n_samples} samples")
    print(f"{'loop':44s} {'IAE':>9s} {'overshoot %':>12s} {'settling s':>11s} "
          f"{'u rms':>8s} success")
    for label, _, m in results:
        print(f"{label:44s} {m['iae']:9.2f} {m['overshoot_pct']:12.2f} {m['settling_time']:11.1f} "
              f"{m['control_rms']:8.3f} {bool(m['success'])}")
    plot(case, gains, results, args.out, args.dpi)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

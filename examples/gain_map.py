"""Gain map: where in the (Kp, Ki) plane a PID loop is accepted, and its IAE surface.

For one process, a grid of ``--grid`` x ``--grid`` (Kp, Ki) pairs, log-spaced over
``--span`` decades on each side of the balanced IMC gains (Kd fixed at its IMC value),
is scored by ``jaxsim.evaluate`` in a single call: every grid point is one lane of the
batched simulator (256 x 256 = 65,536 closed-loop step responses at the paper's 4000 s
horizon). The PNG has two panels:

* acceptance region: success (finite, settled, overshoot < 15 %, steady-state error
  < 1 %), safe but unsuccessful (no failure reason, not accepted) and unsafe (any
  failure reason: divergent, Routh-unstable, non-positive phase margin, ...);
* log10 IAE, filled contours, with the acceptance boundary drawn on top.

The balanced IMC gains (star) and, for a benchmark case, its initial gains (cross) are
marked on both. The default process is the paper's case C1, ``first_order_000018`` of
``benchmark/data/evaluation_cases.csv``; ``--case`` picks another case and
``--k --t --theta`` (FOPDT) or ``--k --tau1 --tau2 --theta`` (SOPDT) give a process
directly.

Examples::

    python examples/gain_map.py                          # C1, 256 x 256, gain_map.png
    python examples/gain_map.py --case second_order_000007 --out sopdt.png
    python examples/gain_map.py --k 0.5 --t 200 --theta 40 --grid 64
    python examples/gain_map.py --grid 16 --sim-time 400 --n-samples 4001   # fast check
"""

from __future__ import annotations

import os

from jaxsim.host import use_host_devices

# Before jax is imported: one host device per core (evaluate shards over them) and
# whole loops compiled (see jaxsim.host).
use_host_devices()
os.environ.setdefault("JAX_ENABLE_X64", "1")

import argparse
import csv
import math
import sys
import time
from importlib import resources

import numpy as np

DEFAULT_CASE = "first_order_000018"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python examples/gain_map.py",
        description=__doc__.split("\n\n")[0] + " Writes a two-panel PNG "
        "(acceptance region, log10 IAE) and prints the wall time.",
        epilog="The grid is scored in one jaxsim.evaluate call with "
        "EvalConfig(features=False).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--case", default=None,
                   help=f"case_id in benchmark/data/evaluation_cases.csv (default {DEFAULT_CASE} "
                   "unless --k/--theta give a process)")
    p.add_argument("--k", type=float, default=None, help="process gain K")
    p.add_argument("--t", type=float, default=None, help="FOPDT time constant T, s")
    p.add_argument("--tau1", type=float, default=None, help="SOPDT first time constant, s")
    p.add_argument("--tau2", type=float, default=None, help="SOPDT second time constant, s")
    p.add_argument("--theta", type=float, default=None, help="dead time, s")
    p.add_argument("--grid", type=int, default=256, help="grid points per axis (lanes = grid^2)")
    p.add_argument("--span", type=float, default=1.0,
                   help="decades on each side of the IMC Kp and Ki covered by the grid")
    p.add_argument("--sim-time", type=float, default=4000.0, help="simulation horizon, s (paper: 4000)")
    p.add_argument("--n-samples", type=int, default=40001, help="samples per response (paper: 40001)")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                   help="simulation precision")
    p.add_argument("--out", default="gain_map.png", help="output PNG path")
    p.add_argument("--dpi", type=int, default=130, help="PNG resolution")
    a = p.parse_args(argv)
    if a.grid < 2:
        p.error(f"--grid must be >= 2, got {a.grid}")
    if not (a.span > 0 and math.isfinite(a.span)):
        p.error(f"--span must be a positive number of decades, got {a.span}")
    direct = [x is not None for x in (a.k, a.t, a.tau1, a.tau2, a.theta)]
    if any(direct) and a.case is not None:
        p.error("give either --case or a process (--k, --t or --tau1/--tau2, --theta), not both")
    if any(direct):
        if a.k is None or a.theta is None:
            p.error("a process given directly needs --k and --theta")
        if (a.t is None) == (a.tau1 is None and a.tau2 is None):
            p.error("a process needs either --t (FOPDT) or --tau1 and --tau2 (SOPDT)")
        if a.t is None and (a.tau1 is None or a.tau2 is None):
            p.error("an SOPDT process needs both --tau1 and --tau2")
        for name in ("k", "t", "tau1", "tau2"):
            v = getattr(a, name)
            if v is not None and not (v > 0 and math.isfinite(v)):
                p.error(f"--{name} must be a finite number > 0, got {v}")
        if not (a.theta >= 0 and math.isfinite(a.theta)):
            p.error(f"--theta must be a finite number >= 0, got {a.theta}")
    elif a.case is None:
        a.case = DEFAULT_CASE
    return a


def load_case(case_id: str) -> dict:
    """Row ``case_id`` of the frozen evaluation pool, numbers as floats (NaN if empty)."""
    path = resources.files("benchmark") / "data" / "evaluation_cases.csv"
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            if row["case_id"] == case_id:
                out = dict(row)
                for key in ("k", "t", "tau1", "tau2", "theta", "init_kp", "init_ki", "init_kd"):
                    out[key] = float(row[key]) if row[key].strip() else math.nan
                return out
    raise SystemExit(f"--case: no case_id {case_id!r} in {path}")


def process(args) -> dict:
    """The process (system, k, t, tau1, tau2, theta), a label and the initial gains."""
    if args.case is not None:
        row = load_case(args.case)
        init = (row["init_kp"], row["init_ki"], row["init_kd"])
        proc = {key: row[key] for key in ("k", "t", "tau1", "tau2", "theta")}
        proc["system"] = row["system"]
        return {"proc": proc, "label": args.case, "init": init}
    sopdt = args.t is None
    proc = {"system": "sopdt" if sopdt else "fopdt", "k": args.k,
            "t": math.nan if sopdt else args.t,
            "tau1": args.tau1 if sopdt else math.nan, "tau2": args.tau2 if sopdt else math.nan,
            "theta": args.theta}
    if sopdt:
        label = f"SOPDT K={args.k:g}, tau1={args.tau1:g} s, tau2={args.tau2:g} s, theta={args.theta:g} s"
    else:
        label = f"FOPDT K={args.k:g}, T={args.t:g} s, theta={args.theta:g} s"
    return {"proc": proc, "label": label, "init": None}


def gain_grid(imc, grid: int, span: float):
    """Kp and Ki axes, log-spaced over ``span`` decades on each side of the IMC gains."""
    factors = np.logspace(-span, span, grid)
    return imc[0] * factors, imc[1] * factors


def score_grid(proc: dict, kp_axis, ki_axis, kd: float, args):
    """One jaxsim.evaluate call over all (Ki, Kp) pairs; returns (out, seconds)."""
    from tqdm import tqdm

    import jaxsim

    kp, ki = np.meshgrid(kp_axis, ki_axis)  # [ki, kp]
    n = kp.size
    cols = {key: np.full(n, proc[key], dtype=object if key == "system" else np.float64)
            for key in ("system", "k", "t", "tau1", "tau2", "theta")}
    config = jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=args.sim_time, n_samples=args.n_samples),
                               dtype=args.dtype, features=False)
    bar = tqdm(total=n, desc="simulating", unit="lane", file=sys.stderr)
    t0 = time.perf_counter()
    out = jaxsim.evaluate(**cols, kp=kp.ravel(), ki=ki.ravel(), kd=np.full(n, kd), config=config,
                          progress=bar.update)
    wall = time.perf_counter() - t0
    bar.close()
    return out, wall


def plot(out: dict, kp_axis, ki_axis, imc, init, title: str, path: str, dpi: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    shape = (len(ki_axis), len(kp_axis))
    success = np.asarray(out["success"], bool).reshape(shape)
    unsafe = np.array([bool(r) for r in out["failure_reason"]]).reshape(shape)
    region = np.where(success, 2, np.where(unsafe, 0, 1))
    iae = np.asarray(out["iae"], np.float64).reshape(shape)
    finite = np.asarray(out["finite"], bool).reshape(shape)
    log_iae = np.where(finite & (iae > 0), np.log10(np.where(iae > 0, iae, 1.0)), np.nan)

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.4), constrained_layout=True)
    colors = ["#c0392b", "#f0b429", "#2e8b57"]
    ax = axes[0]
    ax.pcolormesh(kp_axis, ki_axis, region, cmap=ListedColormap(colors), vmin=-0.5, vmax=2.5,
                  shading="nearest", rasterized=True)
    ax.set_title("acceptance region")
    handles = [Patch(color=colors[2], label=f"success ({success.mean():.1%})"),
               Patch(color=colors[1], label=f"safe, not accepted ({(region == 1).mean():.1%})"),
               Patch(color=colors[0], label=f"unsafe ({unsafe.mean():.1%})")]

    ax = axes[1]
    levels = np.linspace(np.nanmin(log_iae), np.nanmax(log_iae), 21) if np.isfinite(log_iae).any() else 10
    cs = ax.contourf(kp_axis, ki_axis, log_iae, levels=levels, cmap="viridis")
    ax.contour(kp_axis, ki_axis, log_iae, levels=levels[::4] if np.ndim(levels) else 5,
               colors="white", linewidths=0.5, alpha=0.6)
    if success.any() and not success.all():
        ax.contour(kp_axis, ki_axis, success.astype(float), levels=[0.5], colors="black",
                   linewidths=1.4)
    fig.colorbar(cs, ax=ax, label="log10 IAE (blank: non-finite)")
    ax.set_title("log10 IAE (black line: acceptance boundary)")

    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("Kp")
        ax.set_ylabel("Ki [1/s]")
        ax.plot(*imc[:2], marker="*", ms=16, mfc="white", mec="black", ls="none",
                label=f"balanced IMC ({imc[0]:.4g}, {imc[1]:.4g})")
        if init is not None:
            ax.plot(*init[:2], marker="X", ms=12, mfc="#1f5fbf", mec="white", ls="none",
                    label=f"initial gains ({init[0]:.4g}, {init[1]:.4g})")
    marks, _ = axes[0].get_legend_handles_labels()
    axes[0].legend(handles=handles + marks, loc="lower left", fontsize=8, framealpha=0.9)
    axes[1].legend(loc="lower left", fontsize=8, framealpha=0.9)
    fig.suptitle(title)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxsim

    info = process(args)
    proc = info["proc"]
    imc = tuple(float(np.asarray(v).reshape(-1)[0]) for v in jaxsim.imc_gains(
        proc["system"], proc["k"], proc["t"], proc["tau1"], proc["tau2"], proc["theta"],
        style="balanced"))
    kp_axis, ki_axis = gain_grid(imc, args.grid, args.span)
    out, wall = score_grid(proc, kp_axis, ki_axis, imc[2], args)
    n = args.grid ** 2
    print(f"{info['label']}: {n} lanes ({args.grid} x {args.grid}) in one jaxsim.evaluate call: "
          f"{wall:.2f} s wall ({n / wall:,.0f} lanes/s, compile included), "
          f"device {jax.devices()[0].device_kind}, {args.dtype}")
    success = np.asarray(out["success"], bool)
    iae = np.asarray(out["iae"], np.float64)
    print(f"success {success.mean():.1%}, unsafe {np.mean([bool(r) for r in out['failure_reason']]):.1%}")
    if success.any():
        best = int(np.flatnonzero(success)[np.argmin(iae[success])])
        print(f"lowest IAE among accepted grid points: {iae[best]:.4g} at Kp={out['kp'][best]:.4g}, "
              f"Ki={out['ki'][best]:.4g}, Kd={out['kd'][best]:.4g}")
    title = (f"{info['label']} ({proc['system'].upper()}): {args.grid}x{args.grid} gains, "
             f"Kd = {imc[2]:.4g} s (IMC), horizon {args.sim_time:g} s")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    plot(out, kp_axis, ki_axis, imc, info["init"], title, args.out, args.dpi)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

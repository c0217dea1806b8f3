"""Figures of the benchmark (matplotlib, PNG): step responses (Figure 3), Pass@k curves,
the distributions of Figure 4, and exact-delay Bode/Nyquist plots (Figures 8-9)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmark.cases import Case, read_cases
from benchmark.report import read_rounds, run_statistics, summary_rows

# The paper's representative cases C1-C4 (section 4.1.1, Table 1).
PAPER_CASES = ("first_order_000018", "first_order_000055", "second_order_000014", "second_order_000052")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _run_label(d: Path) -> str:
    """The run directory's name (runs are named by the user: imc, identify, deepseek...)."""
    return d.name


def _rows(d: Path) -> dict[str, dict]:
    return {r["case_id"]: r for r in summary_rows(read_rounds(d))}


def _sim_config(d: Path):
    from jaxsim.config import SimConfig

    cfg = json.loads((d / "run.json").read_text())["config"]
    return SimConfig(sim_time=cfg["sim_time"], n_samples=cfg["n_samples"])


def _trajectories(cases: Sequence[Case], gains: np.ndarray, sim):
    import jaxsim

    step = max(1, round(1.0 / sim.dt))
    return jaxsim.simulate_trajectories(
        np.array([c.system for c in cases]), np.array([c.k for c in cases]),
        np.array([c.t for c in cases]), np.array([c.tau1 for c in cases]),
        np.array([c.tau2 for c in cases]), np.array([c.theta for c in cases]),
        gains[:, 0], gains[:, 1], gains[:, 2], config=sim, decimate=step,
    )  # fmt: skip


def step_responses(run_dirs: Sequence[Path], case_ids: Sequence[str], path: Path) -> Path:
    """Initial, IMC and every run's final controller per case (Figure 3)."""
    from benchmark.agents.imc import imc_reference

    plt = _plt()
    cases = {c.case_id: c for c in read_cases(run_dirs[0] / "cases.csv")}
    case_ids = [c for c in case_ids if c in cases]
    sim = _sim_config(run_dirs[0])
    rows = [_rows(d) for d in run_dirs]
    n = len(case_ids)
    fig, axes = plt.subplots(1 if n <= 2 else 2, min(n, 2), figsize=(11, 3.6 * (1 if n <= 2 else 2)),
                             squeeze=False)
    for ax, cid in zip(axes.flat, case_ids):
        c = cases[cid]
        ctrl = {"initial": (c.init_kp, c.init_ki, c.init_kd),
                "IMC balanced": tuple(imc_reference([c])[0])}
        for d, rr in zip(run_dirs, rows):
            if cid in rr:
                r = rr[cid]
                ctrl[_run_label(d)] = (r["final_kp"], r["final_ki"], r["final_kd"])
        g = np.array(list(ctrl.values()), dtype=np.float64)
        tr = _trajectories([c] * len(g), g, sim)
        for j, name in enumerate(ctrl):
            ax.plot(np.asarray(tr.time), np.asarray(tr.y[j]), lw=1.2, label=name,
                    ls="--" if name == "initial" else "-")
        ax.axhline(sim.setpoint, color="k", lw=0.6)
        ax.axhspan(0.95, 1.05, color="0.9", zorder=0)
        ax.set_title(f"{cid}: {c.process_text()}", fontsize=8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("y")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def pass_curves(run_dirs: Sequence[Path], path: Path, max_k: int = 8) -> Path:
    """Pass@k for k = 1..max_k, one panel per process class."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for d in run_dirs:
        stats = run_statistics(list(_rows(d).values()), max_k)
        for ax, cls in zip(axes, ("fopdt", "sopdt")):
            if cls in stats:
                ks = list(range(1, max_k + 1))
                ax.plot(ks, [stats[cls]["pass"][k] for k in ks], marker="o", label=_run_label(d))
    for ax, cls in zip(axes, ("FOPDT", "SOPDT")):
        ax.set_title(cls)
        ax.set_xlabel("k (rounds)")
        ax.set_ylabel("Pass@k [%]")
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def distributions(run_dirs: Sequence[Path], path: Path, max_k: int = 8) -> Path:
    """Figure 4: first-success round ('Not' = never), final overshoot, final sse."""
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    width = 0.8 / max(len(run_dirs), 1)
    for j, d in enumerate(run_dirs):
        rows = list(_rows(d).values())
        for i, cls in enumerate(("fopdt", "sopdt")):
            sel = [r for r in rows if r["system"] == cls]
            if not sel:
                continue
            counts = [sum(r["first_success_round"] == k for r in sel) for k in range(1, max_k + 1)]
            counts.append(sum(not r["success"] for r in sel))
            axes[i, 0].bar(np.arange(max_k + 1) + j * width, counts, width, label=_run_label(d))
            os_ = [r["final_overshoot_pct"] for r in sel if r["final_overshoot_pct"] is not None]
            ss = [r["final_sse_pct"] for r in sel if r["final_sse_pct"] is not None]
            axes[i, 1].hist(os_, bins=np.linspace(0, max(30, max(os_, default=0)), 31), alpha=0.5,
                            label=_run_label(d))
            axes[i, 2].hist(np.log10(np.maximum(ss, 1e-12)), bins=30, alpha=0.5, label=_run_label(d))
    for i, cls in enumerate(("FOPDT", "SOPDT")):
        axes[i, 0].set_xticks(np.arange(max_k + 1) + 0.4 - width / 2,
                              [str(k) for k in range(1, max_k + 1)] + ["Not"])
        axes[i, 0].set_title(f"{cls}: first acceptable round")
        axes[i, 1].set_title(f"{cls}: final overshoot [%]")
        axes[i, 1].axvline(15, color="r", lw=0.8)
        axes[i, 2].set_title(f"{cls}: final sse, log10 [%]")
        axes[i, 2].axvline(0, color="r", lw=0.8)
        for ax in axes[i]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def loop_response(case: Case, kp: float, ki: float, kd: float, w: np.ndarray):
    """Exact-delay open loop L(jw) = C(jw) G(jw) e^{-jw theta}: magnitude and unwrapped phase (deg)."""
    taus = [case.t] if case.system == "fopdt" else [case.tau1, case.tau2]
    mag = case.k * np.hypot(kp, kd * w - ki / w) / np.prod([np.hypot(1, w * t) for t in taus], axis=0)
    phase = np.arctan2(kd * w - ki / w, kp) - sum(np.arctan(w * t) for t in taus) - w * case.theta
    return mag, np.degrees(phase)


def margins(case: Case, kp: float, ki: float, kd: float, n: int = 20000):
    """(phase margin deg, crossover rad/s) at the lowest-margin unity-gain crossover (S20)."""
    w = np.logspace(-5, 5, n) / case.tc
    mag, _ = loop_response(case, kp, ki, kd, w)
    s = np.sign(mag - 1)
    idx = np.nonzero(s[:-1] * s[1:] < 0)[0]
    best = (np.nan, np.nan)
    for i in idx:
        lo, hi = w[i], w[i + 1]
        for _ in range(60):
            mid = np.sqrt(lo * hi)
            if (loop_response(case, kp, ki, kd, np.array([mid]))[0][0] - 1) * (mag[i] - 1) > 0:
                lo = mid
            else:
                hi = mid
        pm = 180 + loop_response(case, kp, ki, kd, np.array([lo]))[1][0]
        if not pm >= best[0]:
            best = (pm, lo)
    return best


def bode_nyquist(case: Case, controllers: dict[str, tuple], path: Path) -> Path:
    """Bode magnitude/phase and Nyquist of each controller, margins marked (Figures 8-9)."""
    plt = _plt()
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(14, 4))
    w = np.logspace(np.log10(0.01 / case.tc), np.log10(50 / max(case.theta, 0.1 * case.tc)), 3000)
    for name, (kp, ki, kd) in controllers.items():
        mag, ph = loop_response(case, kp, ki, kd, w)
        pm, wc = margins(case, kp, ki, kd)
        lab = f"{name}: PM {pm:.1f} deg @ {wc:.3g} rad/s" if np.isfinite(pm) else f"{name}: no crossover"
        line, = a1.loglog(w, mag, label=lab)
        a2.semilogx(w, ph, color=line.get_color())
        L = mag * np.exp(1j * np.radians(ph))
        a3.plot(L.real, L.imag, color=line.get_color(), lw=1)
        if np.isfinite(pm):
            a1.plot([wc], [1], "o", color=line.get_color())
            a2.plot([wc], [pm - 180], "o", color=line.get_color())
            a2.vlines(wc, -180, pm - 180, color=line.get_color(), lw=0.8)
            a3.plot([np.cos(np.radians(pm - 180))], [np.sin(np.radians(pm - 180))], "o", color=line.get_color())
    a1.axhline(1, color="k", lw=0.6)
    a2.axhline(-180, color="k", lw=0.6)
    a1.set_ylabel("|L(jw)|")
    a2.set_ylabel("phase [deg]")
    a2.set_ylim(-540, 90)
    for a in (a1, a2):
        a.set_xlabel("w [rad/s]")
        a.grid(alpha=0.3, which="both")
    t = np.linspace(0, 2 * np.pi, 200)
    a3.plot(np.cos(t), np.sin(t), "k:", lw=0.6)
    a3.plot([-1], [0], "r+", ms=12)
    a3.set_xlim(-3, 1.5)
    a3.set_ylim(-3, 1.5)
    a3.set_aspect("equal")
    a3.set_title("Nyquist (exact delay)")
    a1.legend(fontsize=7)
    a1.set_title(f"{case.case_id}: {case.process_text()}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_all(run_dirs: Sequence[str | Path], out_dir: str | Path) -> list[Path]:
    """Every figure for the runs, written into out_dir; returns the paths."""
    from benchmark.agents.imc import imc_reference

    dirs = [Path(d) for d in run_dirs]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cases = {c.case_id: c for c in read_cases(dirs[0] / "cases.csv")}
    chosen = [c for c in PAPER_CASES if c in cases] or list(cases)[:4]
    paths = [
        pass_curves(dirs, out / "pass_at_k.png"),
        distributions(dirs, out / "distributions.png"),
        step_responses(dirs, chosen, out / "step_responses.png"),
    ]
    rows = [_rows(d) for d in dirs]
    for cid in [c for c in chosen if c in (PAPER_CASES[0], PAPER_CASES[2])] or chosen[:1]:
        c = cases[cid]
        ctrl = {"initial": (c.init_kp, c.init_ki, c.init_kd),
                "IMC balanced": tuple(imc_reference([c])[0])}
        for d, rr in zip(dirs, rows):
            if cid in rr:
                ctrl[_run_label(d)] = (rr[cid]["final_kp"], rr[cid]["final_ki"], rr[cid]["final_kd"])
        paths.append(bode_nyquist(c, ctrl, out / f"bode_nyquist_{cid}.png"))
    return paths

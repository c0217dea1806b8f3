"""Command line: ``python -m jaxsim evaluate IN.csv -o OUT.csv``.

Process-level JAX settings (float64, one host device per core) are made here, before
JAX starts; the library itself never changes global flags.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time

COLUMN_HELP = """\
input columns (header row required; order free; extra columns are ignored):
  system        fopdt | sopdt
  k             process gain K (> 0)
  t             FOPDT time constant T in s (> 0; ignored on SOPDT rows)
  tau1, tau2    SOPDT time constants in s (> 0; ignored on FOPDT rows)
  theta         dead time in s (>= 0)
  kp, ki, kd    ideal parallel PID gains: u = Kp e + Ki \u222be dt + Kd de/dt (the
                candidate, or the current controller on a row with a completion)
  prev_iae      optional: IAE of the controller being replaced (for r_iae); empty on a
                row with a completion: the IAE of that row's kp/ki/kd (the current
                controller) is simulated; empty on a row without one: r_iae = 0
  completion    optional: raw model reply; when non-empty it is parsed (P:..; I:..; D:..
                and the other S5.3 forms) and scored instead of kp/ki/kd
  truncated     optional: true/false, the reply hit the generation limit (r_fmt = 0)

output columns: every input column above (as given), then
  finite              trajectory stayed finite with |y| <= bound
  iae                 integral of |e| (rectangular sum over all N samples, S1)
  overshoot_pct       max(0, (max y - r)/r) * 100
  sse_pct             |mean of the last min(100, N) samples - r|/|r| * 100
  settling_time       s, first sample after the last one outside +-5 % (empty: unsettled)
  settled             the last sample is inside the band
  success             finite, settled, overshoot < 15 %, sse < 1 %
  crossings           significant setpoint crossings (samples outside the band)
  t63                 s after the dead time to reach 63.2 % of r (empty: never)
  attenuation_ratio   |y_p2 - r|/|y_p1 - r| of the first two prominent peaks (0: < 2)
  oscillation_period  s between those peaks (0: fewer than two peaks)
  control_rms         sqrt(mean(u^2))
  routh_stable        Routh-Hurwitz verdict on the [1/1] Pade characteristic polynomial
  phase_margin_deg    exact-delay phase margin, min over crossovers (empty: no crossover)
  crossover_rad_s     gain-crossover frequency of that margin
  gain_margin         1/|L| at the -180 deg phase crossover (inf: none)
  delay_margin_s      smallest extra dead time that destabilises the loop: min over
                      gain crossovers of PM_k [rad] / w_k (PM / crossover_rad_s with one)
  reward              gated reward R of S12 (-1 invalid/unsafe, [-0.5, 0] safe, [0.5, 1] success)
  r_stab, r_perf, r_iae, r_gain, r_fmt, q    its components (S21-S32) and quality score
  failure_reason      empty when safe; parse_error | invalid_sign | divergent |
                      routh_unstable | nonpositive_phase_margin; invalid_input: <why>

A bad row (missing or non-numeric value, non-positive time constant, ...) is reported
on stderr with its row number and column and gets invalid_input; the other rows are
scored normally.

beyond the paper's loop (all off by default): --u-min/--u-max clip the control the
plant receives (with --anti-windup clamp, the integral holds while the control is
beyond a limit and the error pushes further out); --load-time/--load-size add a step
load to the plant input (--relative: limits and load in units of each row's r/K);
--noise-std adds white Gaussian noise to the output the
controller measures (row i of the file gets noise stream i of --noise-seed). The
metrics are those of the process output; the stability columns stay the linear
analysis of S5.1.
"""


def _format(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool,)) or type(value).__name__ == "bool_":
        return "True" if value else "False"
    if isinstance(value, float) or type(value).__name__.startswith("float"):
        v = float(value)
        if math.isnan(v):
            return ""
        return repr(v)
    return str(value)


def _read_csv(path: str):
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None:
                raise SystemExit(f"error: {path}: empty file (a header row is required)")
            rows = list(reader)
            header = [h.strip() for h in reader.fieldnames]
    except FileNotFoundError:
        raise SystemExit(f"error: input file not found: {path}")
    rows = [{(k or "").strip(): v for k, v in row.items()} for row in rows]
    return header, rows


def _loop_options(args) -> dict:
    """SimConfig keyword arguments for the loop options given on the command line."""
    from .config import Actuator, LoadDisturbance, MeasurementNoise

    options = {}
    if args.u_min is not None or args.u_max is not None:
        options["actuator"] = Actuator(
            u_min=-math.inf if args.u_min is None else args.u_min,
            u_max=math.inf if args.u_max is None else args.u_max, anti_windup=args.anti_windup,
            relative=args.relative)
    if (args.load_time is None) != (args.load_size is None):
        raise ValueError("--load-time and --load-size go together")
    if args.load_time is not None:
        options["load"] = LoadDisturbance(time=args.load_time, size=args.load_size,
                                          relative=args.relative)
    if args.noise_std is not None:
        options["noise"] = MeasurementNoise(std=args.noise_std, seed=args.noise_seed)
    return options


def _evaluate_command(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    import numpy as np
    from tqdm import tqdm

    from . import OUTPUT_COLUMNS, Criteria, EvalConfig, SimConfig, evaluate

    header, rows = _read_csv(args.input)
    required = ["system", "k", "theta", "kp", "ki", "kd"]
    missing = [c for c in required if c not in header]
    if missing:
        raise SystemExit(f"error: {args.input}: missing required column(s): {', '.join(missing)} "
                         f"(see --help for the columns)")
    config = EvalConfig(
        sim=SimConfig(sim_time=args.sim_time, n_samples=args.n_samples,
                      setpoint=args.setpoint, y_bound=args.y_bound, **_loop_options(args)),
        criteria=Criteria(overshoot_pct=args.max_overshoot, sse_pct=args.max_sse),
        dtype=args.dtype, features=not args.no_features,
        sample_interval=args.sample_interval)
    optional = [c for c in ("prev_iae", "completion", "truncated") if c in header]
    columns = {c: [row.get(c) for row in rows] for c in ("system", "k", "t", "tau1", "tau2",
                                                        "theta", "kp", "ki", "kd")}
    extra = {c: [row.get(c) for row in rows] for c in optional}
    if "completion" in extra:
        extra["completion"] = [v if (v is not None and v.strip()) else None for v in extra["completion"]]
    n = len(rows)
    started = time.perf_counter()
    results: dict[str, list] = {}
    with tqdm(total=n, unit="row", disable=args.quiet or n < args.progress_min,
              desc="evaluate", file=sys.stderr) as bar:
        for start in range(0, max(n, 1), args.block_rows):
            sl = slice(start, start + args.block_rows)
            part = evaluate(**{c: v[sl] for c, v in columns.items()},
                            **{c: v[sl] for c, v in extra.items()},
                            config=config, errors="mark",
                            noise_stream=np.arange(start, min(start + args.block_rows, n)))
            for key, val in part.items():
                results.setdefault(key, []).extend(list(val))
            bar.update(len(columns["system"][sl]))
            if n == 0:
                break
    reasons = results.get("failure_reason", [])
    n_bad = 0
    for i, reason in enumerate(reasons):
        if isinstance(reason, str) and reason.startswith("invalid_input"):
            n_bad += 1
            print(f"warning: {args.input}: data row {i + 1} (line {i + 2}): "
                  f"{reason.removeprefix('invalid_input: ')}", file=sys.stderr)
    out_columns = [c for c in OUTPUT_COLUMNS[:9]] + optional + list(OUTPUT_COLUMNS[9:])
    raw_inputs = {**columns, **extra}
    with open(args.output, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(out_columns)
        for i in range(n):
            line = []
            for c in out_columns:
                if c in raw_inputs:
                    v = raw_inputs[c][i]
                    line.append("" if v is None else v)
                else:
                    line.append(_format(results[c][i]))
            writer.writerow(line)
    if not args.quiet:
        ok = sum(bool(s) for s in results.get("success", []))
        print(f"{n} rows -> {args.output} in {time.perf_counter() - started:.1f} s "
              f"({ok} successful, {n_bad} invalid)", file=sys.stderr)
    del np
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m jaxsim",
        description="Closed-loop PID evaluation on FOPDT/SOPDT processes (S1-S5 of the paper).")
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser(
        "evaluate", help="simulate, check and score the PID candidates of a CSV file",
        description="Simulate, check and score every row of a CSV file of PID candidates.",
        epilog=COLUMN_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ev.add_argument("input", help="input CSV (columns below)")
    ev.add_argument("-o", "--output", required=True, help="output CSV to write")
    ev.add_argument("--sim-time", type=float, default=4000.0, help="horizon in s (default 4000)")
    ev.add_argument("--n-samples", type=int, default=40001,
                    help="samples N including both ends (default 40001, dt = 0.1 s)")
    ev.add_argument("--setpoint", type=float, default=1.0, help="step setpoint r (> 0; default 1)")
    ev.add_argument("--y-bound", type=float, default=3.0,
                    help="a trajectory with |y| above this is invalid (default 3)")
    ev.add_argument("--max-overshoot", type=float, default=15.0,
                    help="success needs overshoot below this, %% (default 15)")
    ev.add_argument("--max-sse", type=float, default=1.0,
                    help="success needs steady-state error below this, %% (default 1)")
    ev.add_argument("--sample-interval", type=float, default=None,
                    help="compute the time-domain statistics from samples this many s apart "
                         "(e.g. 1.0 for 1-second curves; default: full resolution)")
    ev.add_argument("--no-features", action="store_true",
                    help="skip attenuation ratio and period (faster: no trajectories kept)")
    ev.add_argument("--u-min", type=float, default=None,
                    help="actuator lower limit on the control u (default: none)")
    ev.add_argument("--u-max", type=float, default=None,
                    help="actuator upper limit on the control u (default: none)")
    ev.add_argument("--anti-windup", choices=("clamp", "none"), default="clamp",
                    help="with actuator limits: clamp = conditional integration (default), "
                         "none = the integral winds up")
    ev.add_argument("--load-time", type=float, default=None,
                    help="time in s from which a step load disturbance enters the plant input")
    ev.add_argument("--load-size", type=float, default=None,
                    help="size of that load, in units of u (with --load-time)")
    ev.add_argument("--relative", action="store_true",
                    help="--u-min, --u-max and --load-size in units of each row's steady-state "
                         "input r/K (one setting for processes of any gain)")
    ev.add_argument("--noise-std", type=float, default=None,
                    help="standard deviation of white measurement noise on y (default: none)")
    ev.add_argument("--noise-seed", type=int, default=0,
                    help="seed of the measurement noise (default 0)")
    ev.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                    help="simulation precision (default float64)")
    ev.add_argument("--devices", type=int, default=None,
                    help="host devices to shard lanes over (default: one per CPU core)")
    ev.add_argument("--block-rows", type=int, default=4096,
                    help="rows per evaluation block, bounds memory (default 4096)")
    ev.add_argument("--progress-min", type=int, default=2000,
                    help="show a progress bar from this many rows on (default 2000)")
    ev.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "evaluate":
        if args.block_rows < 1:
            raise SystemExit(f"error: --block-rows must be >= 1, got {args.block_rows}")
        from .host import use_host_devices
        use_host_devices(args.devices)  # before the first JAX computation
        try:
            from .config import SimConfig
            SimConfig(sim_time=args.sim_time, n_samples=args.n_samples, setpoint=args.setpoint,
                      y_bound=args.y_bound, **_loop_options(args))
        except ValueError as exc:
            raise SystemExit(f"error: {exc}")
        return _evaluate_command(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())

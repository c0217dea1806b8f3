"""Pure conversions between the wire messages and jaxsim's columnar numpy form.

Both sides use this module: the server decodes requests into the columns that
``jaxsim.evaluate`` takes and encodes its output; the client does the reverse. It
imports neither grpc nor JAX (the training processes share their GPU with torch and
vLLM), only numpy and the generated messages.

Validation lives here too. A malformed request raises :class:`RequestError`, which
names the item index and the field; the service turns it into INVALID_ARGUMENT. A
well-formed but bad candidate is not an error: jaxsim scores it with reward -1.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from reward_server import wire
from reward_server.proto import reward_pb2 as pb

REWARD_VERSION = "pidtune-reward-v2"
"""Version of the reward definition (S5) this package was built against."""

INPUT_COLUMNS = ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
OPTIONAL_INPUT_COLUMNS = ("prev_iae", "completion", "truncated")

# Output columns of jaxsim.evaluate after the echoed inputs, in order, with the wire
# message that carries each one. Kept here (not imported from jaxsim) so that the client
# never imports JAX; tests/reward_server/test_convert.py checks it against
# jaxsim.OUTPUT_COLUMNS.
METRIC_COLUMNS = (
    "finite",
    "iae",
    "overshoot_pct",
    "sse_pct",
    "settling_time",
    "settled",
    "success",
    "crossings",
    "t63",
    "attenuation_ratio",
    "oscillation_period",
    "control_rms",
    "routh_stable",
    "phase_margin_deg",
    "crossover_rad_s",
    "gain_margin",
    "delay_margin_s",
    "reward",
    "r_stab",
    "r_perf",
    "r_iae",
    "r_gain",
    "r_fmt",
    "q",
    "failure_reason",
)
_METRICS_FIELDS = tuple(f.name for f in pb.Metrics.DESCRIPTOR.fields)
_STABILITY_FIELDS = tuple(f.name for f in pb.Stability.DESCRIPTOR.fields)
_COMPONENT_FIELDS = tuple(f.name for f in pb.RewardComponents.DESCRIPTOR.fields)
_TOP_FIELDS = ("reward", "success", "failure_reason")

BOOL_COLUMNS = frozenset({"finite", "settled", "success", "routh_stable"})
INT_COLUMNS = frozenset({"crossings"})
STR_COLUMNS = frozenset({"failure_reason"})

SYSTEMS = {"fopdt": pb.PROCESS_TYPE_FOPDT, "sopdt": pb.PROCESS_TYPE_SOPDT}


def output_columns(
    has_prev_iae: bool, has_completion: bool, has_truncated: bool = False
) -> tuple[str, ...]:
    """The keys of ``jaxsim.evaluate``'s output, in order: the inputs, the optional
    inputs that were given (echoed right after them), then the results."""
    given = {
        "prev_iae": has_prev_iae,
        "completion": has_completion,
        "truncated": has_truncated,
    }
    optional = [name for name in OPTIONAL_INPUT_COLUMNS if given[name]]
    return (*INPUT_COLUMNS, *optional, *METRIC_COLUMNS)


class RequestError(ValueError):
    """A malformed request. ``str()`` names the item and the field."""

    def __init__(self, message: str, *, index: int | None = None, field: str = ""):
        self.index = index
        self.field = field
        where = f"items[{index}]" if index is not None else ""
        if field:
            where = f"{where}.{field}" if where else field
        super().__init__(f"{where}: {message}" if where else message)


@dataclasses.dataclass(frozen=True)
class Limits:
    """What a request may hold (server configuration)."""

    max_items: int = 4096
    max_theta: float = 200.0  # s


# --------------------------------------------------------------------------- client


def as_bool(v: Any) -> bool:
    """A truncation flag as jaxsim reads it (None/NaN/""/"false"/"0" are False)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return False
    if isinstance(v, str):
        s = v.strip().lower()
        if s in ("", "0", "false", "no", "n", "f"):
            return False
        if s in ("1", "true", "yes", "y", "t"):
            return True
        raise ValueError(f"not a boolean: {v!r}")
    return bool(v)


def echo_numbers(values: Any, n: int) -> np.ndarray:
    """An input column as ``jaxsim.evaluate`` echoes it (None -> NaN, dtype kept)."""
    if values is None:
        return np.full(n, np.nan)
    arr = np.asarray(values).reshape(-1)
    if arr.dtype == object:
        try:
            return np.array(
                [
                    np.nan
                    if v is None or (isinstance(v, str) and not v.strip())
                    else float(v)
                    for v in arr
                ]
            )
        except (TypeError, ValueError):
            return arr
    return arr


def echo_inputs(
    system,
    k,
    t,
    tau1,
    tau2,
    theta,
    kp,
    ki,
    kd,
    prev_iae=None,
    completion=None,
    truncated=None,
) -> dict[str, np.ndarray]:
    """The input columns of ``jaxsim.evaluate``'s output, built the way it builds them."""
    system_col = np.asarray(system, dtype=object).reshape(-1)
    n = system_col.shape[0]
    out = {"system": system_col}
    for name, v in (
        ("k", k),
        ("t", t),
        ("tau1", tau1),
        ("tau2", tau2),
        ("theta", theta),
        ("kp", kp),
        ("ki", ki),
        ("kd", kd),
    ):
        out[name] = echo_numbers(v, n)
    if prev_iae is not None:
        out["prev_iae"] = echo_numbers(prev_iae, n)
    if completion is not None:
        out["completion"] = np.asarray(completion, dtype=object).reshape(-1)
    if truncated is not None:
        out["truncated"] = np.asarray(
            [as_bool(v) for v in np.asarray(truncated, dtype=object).reshape(-1)],
            dtype=bool,
        )
    return out


def _column(
    name: str, values: Any, n: int | None, dtype: Any = np.float64
) -> np.ndarray:
    if values is None:
        if n is None:
            raise ValueError(f"column {name!r} is missing")
        return np.full(n, np.nan) if dtype is np.float64 else np.zeros(n, dtype=dtype)
    if dtype is bool:
        arr = np.asarray(
            [as_bool(v) for v in np.asarray(values, dtype=object).reshape(-1)]
        )
        return _column(name, arr, n, None)
    arr = np.asarray(values, dtype=dtype)
    if arr.ndim != 1:
        raise ValueError(f"column {name!r} must be 1-D, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"column {name!r} has {arr.shape[0]} rows, expected {n}")
    return arr


def score_request_from_columns(
    system: Sequence[str],
    k: Any,
    t: Any,
    tau1: Any,
    tau2: Any,
    theta: Any,
    kp: Any,
    ki: Any,
    kd: Any,
    prev_iae: Any = None,
    completion: Sequence[str | None] | None = None,
    *,
    truncated: Any = None,
    group_id: Sequence[str] | None = None,
) -> pb.ScoreRequest:
    """Build a ScoreRequest from ``jaxsim.evaluate``'s columns.

    kp/ki/kd are the current controller's gains; a row without a completion (None) has
    them as its candidate, as in ``jaxsim.evaluate``. NaN ``prev_iae`` means absent.

    Raises:
      ValueError: ragged columns or an unknown ``system`` value (names row and value).
    """
    sys_list = [str(s) for s in np.asarray(system, dtype=object).reshape(-1)]
    n = len(sys_list)
    types = []
    for i, s in enumerate(sys_list):
        code = SYSTEMS.get(s.strip().lower())
        if code is None:
            raise ValueError(f"system[{i}] = {s!r}: must be 'fopdt' or 'sopdt'")
        types.append(code)
    cols = {name: np.asarray(_column(name, v, n), dtype=np.float64)
            for name, v in (("k", k), ("t", t), ("tau1", tau1), ("tau2", tau2),
                            ("theta", theta), ("kp", kp), ("ki", ki), ("kd", kd))}
    prev = None if prev_iae is None else np.asarray(_column("prev_iae", prev_iae, n), np.float64)
    comp = None if completion is None else list(np.asarray(completion, dtype=object))
    if comp is not None and len(comp) != n:
        raise ValueError(f"column 'completion' has {len(comp)} rows, expected {n}")
    trunc = np.asarray(_column("truncated", truncated, n, bool), dtype=bool)
    if group_id is not None and len(group_id) != n:
        raise ValueError(f"column 'group_id' has {len(group_id)} rows, expected {n}")

    # Column-wise encoding (reward_server.wire), then one parse. Item i: its process
    # (t for FOPDT rows, tau1/tau2 for SOPDT rows), the current gains, prev_iae when
    # given and not NaN, the group id, and the completion, or the current gains as the
    # candidate for a row without text (jaxsim scores those rows from kp/ki/kd).
    codes = np.asarray(types, np.int64)
    fopdt = codes == pb.PROCESS_TYPE_FOPDT
    proc_cols = {**cols, "type": codes}
    process = pb.Process.DESCRIPTOR
    fopdt_proc = wire.scalar_rows(process, proc_cols, n, ["type", "k", "t", "theta"])
    sopdt_proc = wire.scalar_rows(process, proc_cols, n, ["type", "k", "tau1", "tau2", "theta"])
    gains = wire.scalar_rows(pb.Gains.DESCRIPTOR, {"kp": cols["kp"], "ki": cols["ki"],
                                                   "kd": cols["kd"]}, n)
    texts = [None] * n if comp is None else [c if isinstance(c, str) else None for c in comp]
    has_text = np.array([c is not None for c in texts], dtype=bool).reshape(n)
    columns = [
        [f if is_fopdt else s for f, s, is_fopdt in zip(
            wire.row_bytes(wire.embedded(1, fopdt_proc)),
            wire.row_bytes(wire.embedded(1, sopdt_proc)), fopdt.tolist())],
        wire.row_bytes(wire.embedded(2, gains)),
    ]
    if prev is not None:
        columns.append(wire.row_bytes(
            wire.scalar_rows(pb.ScoreItem.DESCRIPTOR, {"prev_iae": prev}, n, ["prev_iae"]),
            ~np.isnan(prev)))
    if group_id is not None:
        columns.append([wire.string_field(4, str(g)) for g in group_id])
    candidate = wire.row_bytes(wire.embedded(6, gains), ~has_text)
    if has_text.any():
        cut = b"\x10\x01"  # Completion.truncated = true
        candidate = [c if t is None else
                     wire.length_delimited(5, wire.string_field(1, t) + (cut if cut_i else b""))
                     for c, t, cut_i in zip(candidate, texts, trunc.tolist())]
    columns.append(candidate)
    return pb.ScoreRequest.FromString(
        wire.repeated(1, [b"".join(parts) for parts in zip(*columns)]))


def result_columns(
    results: Sequence[pb.ScoreResult] | Sequence[pb.SimulateResult],
) -> dict[str, np.ndarray]:
    """Per-item results -> the metric/reward columns of ``jaxsim.evaluate`` (numpy)."""
    n = len(results)
    out: dict[str, list] = {}
    is_score = n == 0 or isinstance(results[0], pb.ScoreResult)
    metrics = [r.metrics for r in results]
    stability = [r.stability for r in results]
    for f in _METRICS_FIELDS:
        out[f] = [getattr(m, f) for m in metrics]
    for f in _STABILITY_FIELDS:
        out[f] = [getattr(s, f) for s in stability]
    if is_score:
        comps = [r.components for r in results]
        for f in _COMPONENT_FIELDS:
            out[f] = [getattr(c, f) for c in comps]
        for f in _TOP_FIELDS:
            out[f] = [getattr(r, f) for r in results]
    return {name: _typed(name, out[name]) for name in METRIC_COLUMNS if name in out}


def _typed(name: str, values: list) -> np.ndarray:
    if name in BOOL_COLUMNS:
        return np.asarray(values, dtype=bool)
    if name in INT_COLUMNS:
        return np.asarray(values, dtype=np.int64)
    if name in STR_COLUMNS:
        return np.asarray(values, dtype=object)
    return np.asarray(values, dtype=np.float64)


def parsed_columns(response: pb.ScoreResponse) -> dict[str, np.ndarray]:
    """The simulated gains per item (parsed from the completion, or the candidate's)."""
    return {
        f"parsed_{g}": np.asarray([getattr(r.parsed, g) for r in response.results])
        for g in ("kp", "ki", "kd")
    }


def settings_dict(sim: pb.SimSettings, criteria: pb.CriteriaSettings) -> dict[str, Any]:
    """Settings messages as a flat dict (``sim.*`` and ``criteria.*`` keys)."""
    out: dict[str, Any] = {}
    for prefix, msg in (("sim", sim), ("criteria", criteria)):
        for f in msg.DESCRIPTOR.fields:
            out[f"{prefix}.{f.name}"] = getattr(msg, f.name)
    return out


# --------------------------------------------------------------------------- server


def _first_bad(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _check_count(n: int, limits: Limits) -> None:
    if n == 0:
        raise RequestError("request has no items", field="items")
    if n > limits.max_items:
        raise RequestError(
            f"request has {n} items, more than the limit of {limits.max_items} "
            "(server flag --max-items)",
            field="items",
        )


class _Rows:
    """The process and gains fields of a request's items, filled in one pass over them
    (``gains``: a ScoreItem's current gains, a SimulateItem's gains).

    Reading each item once, keeping its sub-messages in locals, decodes a 4,096-item
    ScoreRequest in 8.0 ms against 11.2 ms for one pass per field: upb's attribute
    access is the cost, and every pass paid it again for the same sub-messages.
    """

    def __init__(self, n: int):
        self.has_process = np.zeros(n, bool)
        self.type = np.zeros(n, np.int64)
        self.process = {name: np.empty(n) for name in ("k", "t", "tau1", "tau2", "theta")}
        self.gains = {name: np.empty(n) for name in ("kp", "ki", "kd")}

    def read_process(self, i: int, item) -> None:
        self.has_process[i] = item.HasField("process")
        p = item.process
        self.type[i] = p.type
        c = self.process
        c["k"][i], c["t"][i], c["tau1"][i], c["tau2"][i], c["theta"][i] = (
            p.k, p.t, p.tau1, p.tau2, p.theta)


def _process_columns(rows: _Rows, limits: Limits, prefix: str = "process") -> dict[str, np.ndarray]:
    """Validate processes; FOPDT rows get tau1 = tau2 = NaN, SOPDT rows t = NaN."""
    missing = _first_bad(~rows.has_process)
    if missing is not None:
        raise RequestError("missing", index=missing, field=prefix)
    types = rows.type
    bad = _first_bad(
        (types != pb.PROCESS_TYPE_FOPDT) & (types != pb.PROCESS_TYPE_SOPDT)
    )
    if bad is not None:
        code = int(types[bad])
        name = (
            pb.ProcessType.Name(code) if code in pb.ProcessType.values() else str(code)
        )
        raise RequestError(
            f"{name} is not a process type; use PROCESS_TYPE_FOPDT or PROCESS_TYPE_SOPDT",
            index=bad,
            field=f"{prefix}.type",
        )
    fopdt = types == pb.PROCESS_TYPE_FOPDT
    cols = dict(rows.process)

    def positive(name: str, where: np.ndarray) -> None:
        v = cols[name]
        bad = _first_bad(where & ~(np.isfinite(v) & (v > 0)))
        if bad is not None:
            raise RequestError(
                f"{float(v[bad])!r} must be finite and > 0",
                index=bad,
                field=f"{prefix}.{name}",
            )

    positive("k", np.ones(len(types), dtype=bool))
    positive("t", fopdt)
    positive("tau1", ~fopdt)
    positive("tau2", ~fopdt)
    theta = cols["theta"]
    bad = _first_bad(~(np.isfinite(theta) & (theta >= 0)))
    if bad is not None:
        raise RequestError(
            f"{float(theta[bad])!r} must be finite and >= 0",
            index=bad,
            field=f"{prefix}.theta",
        )
    bad = _first_bad(theta > limits.max_theta)
    if bad is not None:
        raise RequestError(
            f"{float(theta[bad])!r} s is beyond the configured maximum dead time "
            f"{limits.max_theta!r} s (server flag --max-theta)",
            index=bad,
            field=f"{prefix}.theta",
        )
    cols["t"] = np.where(fopdt, cols["t"], np.nan)
    cols["tau1"] = np.where(fopdt, np.nan, cols["tau1"])
    cols["tau2"] = np.where(fopdt, np.nan, cols["tau2"])
    system = np.where(fopdt, "fopdt", "sopdt").astype(object)
    return {"system": system, **cols}


def columns_from_score_request(
    request: pb.ScoreRequest, limits: Limits
) -> dict[str, Any]:
    """Decode and validate a ScoreRequest into ``jaxsim.evaluate`` keyword columns.

    Returns a dict with the nine input columns (kp/ki/kd: the candidate's gains, or
    the current controller's on completion items, as ``jaxsim.evaluate`` takes them),
    ``prev_iae`` (NaN where absent), ``completion`` (object array, None for gains
    candidates), ``truncated`` (bool), ``current_kp``/``current_ki``/``current_kd``
    (the current controller) and ``group_id`` (list of str); the last four are not
    jaxsim inputs.

    Raises:
      RequestError: the request is malformed (see the module docstring).
    """
    items = request.items
    n = len(items)
    _check_count(n, limits)
    rows = _Rows(n)
    cur = rows.gains  # the current controller's gains
    kp, ki, kd = np.empty(n), np.empty(n), np.empty(n)  # the candidates
    no_candidate = np.zeros(n, bool)
    prev_iae = np.full(n, np.nan)
    prev_set = np.zeros(n, bool)
    completion = np.full(n, None, dtype=object)
    truncated = np.zeros(n, dtype=bool)
    group_id = [""] * n
    for i, it in enumerate(items):
        rows.read_process(i, it)
        c = it.current
        cur_i = c.kp, c.ki, c.kd
        cur["kp"][i], cur["ki"][i], cur["kd"][i] = cur_i
        which = it.WhichOneof("candidate")
        if which == "gains":
            g = it.gains
            kp[i], ki[i], kd[i] = g.kp, g.ki, g.kd
        else:
            kp[i], ki[i], kd[i] = cur_i
            if which == "completion":
                text = it.completion
                completion[i], truncated[i] = text.text, text.truncated
            else:
                no_candidate[i] = True
        if it.HasField("prev_iae"):
            prev_set[i] = True
            prev_iae[i] = it.prev_iae
        group_id[i] = it.group_id
    cols = _process_columns(rows, limits)
    bad = _first_bad(no_candidate)
    if bad is not None:
        raise RequestError(
            "no candidate: set exactly one of 'completion' or 'gains'",
            index=bad,
            field="candidate",
        )
    # Current gains are echoed as inputs; a candidate's own gains may be anything
    # (jaxsim scores negative or non-finite gains as invalid).
    current = np.stack([cur["kp"], cur["ki"], cur["kd"]], axis=1)
    bad = _first_bad(~np.all(np.isfinite(current), axis=1))
    if bad is not None:
        j = int(np.flatnonzero(~np.isfinite(current[bad]))[0])
        raise RequestError(
            f"{float(current[bad, j])!r} must be finite",
            index=bad,
            field=f"current.{('kp', 'ki', 'kd')[j]}",
        )
    bad = _first_bad(~np.isfinite(prev_iae) & prev_set)
    if bad is None:
        bad = _first_bad(prev_iae < 0)
    if bad is not None:
        raise RequestError(
            f"{float(prev_iae[bad])!r} must be finite and >= 0 (leave it unset when unknown)",
            index=bad,
            field="prev_iae",
        )
    cols.update(kp=kp, ki=ki, kd=kd, prev_iae=prev_iae, completion=completion)
    # The current controller apart from a gains candidate: the server simulates it
    # for R_iae when prev_iae is unset (jaxsim.evaluate(current=...)).
    cols.update(current_kp=cur["kp"], current_ki=cur["ki"], current_kd=cur["kd"])
    cols["truncated"] = truncated
    cols["group_id"] = group_id
    return cols


def columns_from_simulate_request(
    request: pb.SimulateRequest, limits: Limits
) -> dict[str, Any]:
    """Decode and validate a SimulateRequest into ``jaxsim.evaluate`` columns (gains rows)."""
    items = request.items
    n = len(items)
    _check_count(n, limits)
    rows = _Rows(n)
    gains = rows.gains
    has_gains = np.zeros(n, bool)
    for i, it in enumerate(items):
        rows.read_process(i, it)
        has_gains[i] = it.HasField("gains")
        g = it.gains
        gains["kp"][i], gains["ki"][i], gains["kd"][i] = g.kp, g.ki, g.kd
    cols = _process_columns(rows, limits)
    missing = _first_bad(~has_gains)
    if missing is not None:
        raise RequestError("missing", index=missing, field="gains")
    cols.update(gains)
    return cols


def _lists(out: Mapping[str, np.ndarray], names: Sequence[str]) -> list[list]:
    return [np.asarray(out[name]).tolist() for name in names]


def _rows(out: Mapping[str, np.ndarray], names: Sequence[str]) -> list[dict]:
    """Per-row ``{field: value}`` dicts: message fields initialised from dicts are built
    in place, which is faster than building sub-messages and copying them in."""
    return [dict(zip(names, row)) for row in zip(*_lists(out, names))]


def _metrics_and_stability(out: Mapping[str, np.ndarray]) -> tuple[list, list]:
    return _rows(out, _METRICS_FIELDS), _rows(out, _STABILITY_FIELDS)


def score_result_rows(out: Mapping[str, np.ndarray], group_id: Sequence[str]) -> np.ndarray:
    """Every row of ``jaxsim.evaluate(..., scored_gains=True)``'s output encoded as one
    ScoreResult message body (its ``parsed`` gains are the scored ones): an object array
    of bytes, row-aligned (so it is sliced per request like any column).

    The rows are laid out column-wise (``reward_server.wire``): about 10x faster than
    building a message object per item, and the micro-batcher encodes a whole coalesced
    batch at once.
    """
    n = len(out["reward"])
    failure = [str(f) for f in np.asarray(out["failure_reason"], dtype=object).reshape(n)]
    unsafe = np.array([bool(f) for f in failure], dtype=bool).reshape(n)
    success = np.asarray(out["success"], dtype=bool).reshape(n)
    top = {
        "reward": out["reward"],
        "success": success,
        "safe": ~unsafe,
        "status": np.where(unsafe, pb.ITEM_STATUS_UNSAFE,
                           np.where(success, pb.ITEM_STATUS_SUCCESS, pb.ITEM_STATUS_SAFE)),
    }
    gains = {g: out[f"scored_{g}"] for g in ("kp", "ki", "kd")}
    result = pb.ScoreResult.DESCRIPTOR
    fixed = np.concatenate([
        wire.scalar_rows(result, top, n, ["reward"]),
        wire.embedded(2, wire.scalar_rows(pb.RewardComponents.DESCRIPTOR, out, n)),
        wire.embedded(3, wire.scalar_rows(pb.Gains.DESCRIPTOR, gains, n)),
        wire.embedded(4, wire.scalar_rows(pb.Metrics.DESCRIPTOR, out, n)),
        wire.embedded(5, wire.scalar_rows(pb.Stability.DESCRIPTOR, out, n)),
        wire.scalar_rows(result, top, n, ["success", "safe", "status"]),
    ], axis=1)
    group_id = [str(g) for g in group_id]
    reasons = {f: wire.string_field(9, f) for f in set(failure)}
    groups = {g: wire.string_field(10, g) for g in set(group_id)}
    rows = np.empty(n, dtype=object)
    rows[:] = [row + reasons[f] + groups[g]
               for row, f, g in zip(wire.row_bytes(fixed), failure, group_id)]
    return rows


def score_response_from_rows(
    rows: Sequence[bytes],
    *,
    reward_version: str,
    sim: pb.SimSettings,
    criteria: pb.CriteriaSettings,
) -> pb.ScoreResponse:
    """A ScoreResponse holding the encoded ``rows`` (see :func:`score_result_rows`) in order."""
    rest = pb.ScoreResponse(reward_version=reward_version, sim=sim, criteria=criteria)
    return pb.ScoreResponse.FromString(wire.repeated(1, list(rows)) + rest.SerializeToString())


def score_response_from_columns(
    out: Mapping[str, np.ndarray],
    group_id: Sequence[str],
    *,
    reward_version: str,
    sim: pb.SimSettings,
    criteria: pb.CriteriaSettings,
) -> pb.ScoreResponse:
    """Encode ``jaxsim.evaluate(..., scored_gains=True)``'s output as a ScoreResponse."""
    return score_response_from_rows(score_result_rows(out, group_id),
                                    reward_version=reward_version, sim=sim, criteria=criteria)


def simulate_response_from_columns(
    out: Mapping[str, np.ndarray],
    *,
    time: np.ndarray | None,
    trajectories: Mapping[str, np.ndarray] | None,
    reward_version: str,
    sim: pb.SimSettings,
    criteria: pb.CriteriaSettings,
) -> pb.SimulateResponse:
    """Encode metrics (and optional y/u/e trajectories [rows, M]) as a SimulateResponse."""
    metrics, stability = _metrics_and_stability(out)
    results = [
        pb.SimulateResult(metrics=m, stability=s) for m, s in zip(metrics, stability)
    ]
    if trajectories is not None:
        for i, r in enumerate(results):
            r.trajectory.y.extend(trajectories["y"][i].tolist())
            r.trajectory.u.extend(trajectories["u"][i].tolist())
            r.trajectory.e.extend(trajectories["e"][i].tolist())
    resp = pb.SimulateResponse(
        results=results, reward_version=reward_version, sim=sim, criteria=criteria
    )
    if time is not None:
        resp.time.extend(np.asarray(time).tolist())
    return resp

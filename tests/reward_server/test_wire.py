"""wire.py: the column-wise encoding decodes to exactly the messages built item by item."""

import numpy as np
import pytest

from reward_server import convert, wire
from reward_server.proto import reward_pb2 as pb


def _reference_response(out, group_id, reward_version, sim, criteria):
    """ScoreResponse built one message object per item, straight from the proto's fields."""
    results = []
    for i in range(len(out["reward"])):
        failure = str(out["failure_reason"][i])
        success = bool(out["success"][i])
        status = (pb.ITEM_STATUS_UNSAFE if failure else
                  pb.ITEM_STATUS_SUCCESS if success else pb.ITEM_STATUS_SAFE)
        def sub(msg, i=i):
            return msg(**{f.name: out[f.name][i].item() for f in msg.DESCRIPTOR.fields})

        results.append(pb.ScoreResult(
            reward=float(out["reward"][i]), components=sub(pb.RewardComponents),
            parsed=pb.Gains(**{g: float(out[f"scored_{g}"][i]) for g in ("kp", "ki", "kd")}),
            metrics=sub(pb.Metrics), stability=sub(pb.Stability), success=success,
            safe=not failure, status=status, failure_reason=failure, group_id=str(group_id[i])))
    return pb.ScoreResponse(results=results, reward_version=reward_version, sim=sim, criteria=criteria)


def _random_output(n, rng):
    special = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1e-300, -1e300, 5e-324])
    def doubles():
        x = rng.normal(size=n) * 10.0 ** rng.integers(-5, 6, n)
        pick = rng.random(n) < 0.3
        x[pick] = rng.choice(special, pick.sum())
        return x
    out = {}
    for msg in (pb.Metrics, pb.Stability, pb.RewardComponents):
        for f in msg.DESCRIPTOR.fields:
            if f.type == f.TYPE_DOUBLE:
                out[f.name] = doubles()
            elif f.type == f.TYPE_BOOL:
                out[f.name] = rng.random(n) < 0.5
            else:  # crossings: zero, small, and values needing several varint bytes
                out[f.name] = rng.choice([0, 1, 127, 128, 40000, 2**40], n).astype(np.int64)
    out["reward"] = doubles()
    out["success"] = rng.random(n) < 0.5
    out["failure_reason"] = np.array(rng.choice(["", "", "parse_error", "divergent", "routh_unstable"], n),
                                     dtype=object)
    out.update({f"scored_{g}": doubles() for g in ("kp", "ki", "kd")})
    groups = rng.choice(["", "g0", "grüppe-1", "x" * 300], n)
    return out, list(groups)


@pytest.mark.parametrize("n", [0, 1, 7, 1000])
def test_score_response_matches_item_by_item_messages(n):
    rng = np.random.default_rng(n)
    out, groups = _random_output(n, rng)
    sim = pb.SimSettings(sim_time=4000.0, n_samples=40001, setpoint=1.0, y_bound=3.0,
                         dtype="float64", max_theta=200.0)
    crit = pb.CriteriaSettings()
    fast = convert.score_response_from_columns(out, groups, reward_version="v1",
                                               sim=sim, criteria=crit)
    ref = _reference_response(out, groups, "v1", sim, crit)
    # Byte-equal canonical serialisations: every field value equal, NaN bits included.
    assert fast.SerializeToString(deterministic=True) == ref.SerializeToString(deterministic=True)
    assert len(fast.results) == n


def test_varints_of_one_width_decode_to_their_values():
    values = np.array([0, 1, 127, 128, 300, 2**31, 2**62, -1, -(2**40)], np.int64)
    rows = wire.embedded(4, wire.scalar_rows(pb.Metrics.DESCRIPTOR, {
        **{f.name: np.zeros(len(values)) for f in pb.Metrics.DESCRIPTOR.fields},
        "crossings": values}, len(values)))
    assert rows.shape[1] == rows[0].size  # one width for every row
    data = wire.repeated(1, wire.row_bytes(rows))
    got = [r.metrics.crossings for r in pb.ScoreResponse.FromString(data).results]
    assert got == values.tolist()


def test_varint_is_minimal():
    assert wire.varint(0) == b"\x00" and wire.varint(127) == b"\x7f"
    assert wire.varint(300) == b"\xac\x02"
    assert wire.varint(-1) == b"\xff" * 9 + b"\x01"


def test_non_scalar_fields_are_refused():
    with pytest.raises(TypeError, match="components"):
        wire.scalar_rows(pb.ScoreResult.DESCRIPTOR, {}, 1, ["components"])


def test_rows_and_repeated_fields_frame_each_body():
    rng = np.random.default_rng(3)
    n = 50
    table = rng.integers(0, 256, (n, 5)).astype(np.uint8)
    present = rng.random(n) < 0.6
    rows = wire.row_bytes(table, present)
    assert rows == [bytes(table[i]) if present[i] else b"" for i in range(n)]
    bodies = [r + b"x" * int(k) for r, k in zip(rows, rng.integers(0, 300, n))]  # lengths up to 304
    assert wire.repeated(7, bodies) == b"".join(b"\x3a" + wire.varint(len(b)) + b for b in bodies)


def _reference_request(system, k, t, tau1, tau2, theta, kp, ki, kd, prev_iae=None,
                       completion=None, truncated=None, group_id=None):
    """ScoreRequest built one message object per item."""
    items = []
    for i, s in enumerate(system):
        if s == "fopdt":
            process = pb.Process(type=pb.PROCESS_TYPE_FOPDT, k=k[i], t=t[i], theta=theta[i])
        else:
            process = pb.Process(type=pb.PROCESS_TYPE_SOPDT, k=k[i], tau1=tau1[i], tau2=tau2[i],
                                 theta=theta[i])
        current = pb.Gains(kp=kp[i], ki=ki[i], kd=kd[i])
        item = pb.ScoreItem(process=process, current=current)
        if prev_iae is not None and not np.isnan(prev_iae[i]):
            item.prev_iae = prev_iae[i]
        if group_id is not None:
            item.group_id = str(group_id[i])
        text = None if completion is None else completion[i]
        if isinstance(text, str):
            item.completion.text = text
            item.completion.truncated = bool(truncated[i]) if truncated is not None else False
        else:
            item.gains.CopyFrom(current)
        items.append(item)
    return pb.ScoreRequest(items=items)


@pytest.mark.parametrize("n", [0, 1, 9, 300])
@pytest.mark.parametrize("with_text", [False, True])
def test_score_request_matches_item_by_item_messages(n, with_text):
    rng = np.random.default_rng(n + 10 * with_text)
    system = list(rng.choice(["fopdt", "sopdt"], n))
    sop = np.array([s == "sopdt" for s in system], dtype=bool)
    cols = {
        "system": system, "k": rng.uniform(0.1, 3, n),
        "t": np.where(sop, np.nan, rng.uniform(1, 500, n)),
        "tau1": np.where(sop, rng.uniform(1, 100, n), np.nan),
        "tau2": np.where(sop, rng.uniform(1, 50, n), np.nan),
        "theta": rng.choice([0.0, 1.5, 200.0], n), "kp": rng.normal(size=n),
        "ki": rng.choice([0.0, -0.0, 1e-9, np.inf], n), "kd": rng.normal(size=n),
        "prev_iae": rng.choice([np.nan, 0.0, 12.5, 1e300], n),
    }
    if with_text:
        cols["completion"] = list(rng.choice(np.array(["Kp=1, Ki=0.1, Kd=0", "", "ünïcode " * 40, None, np.nan],
                                                      dtype=object), n))
        cols["truncated"] = rng.random(n) < 0.5
        cols["group_id"] = list(rng.choice(["", "g1", "prompt-ß"], n))
    fast = convert.score_request_from_columns(**cols)
    ref = _reference_request(**cols)
    assert fast.SerializeToString(deterministic=True) == ref.SerializeToString(deterministic=True)
    assert len(fast.items) == n

"""wire.py: the column-wise encoding decodes to exactly the messages built item by item."""

import numpy as np
import pytest

from reward_server import convert, wire
from reward_server.proto import reward_pb2 as pb


def _reference_response(out, parsed, group_id, reward_version, sim, criteria):
    """ScoreResponse built one message object per item, straight from the proto's fields."""
    results = []
    for i in range(len(out["reward"])):
        failure = str(out["failure_reason"][i])
        success = bool(out["success"][i])
        status = (pb.ITEM_STATUS_UNSAFE if failure else
                  pb.ITEM_STATUS_SUCCESS if success else pb.ITEM_STATUS_SAFE)
        sub = lambda msg: msg(**{f.name: out[f.name][i].item() for f in msg.DESCRIPTOR.fields})
        results.append(pb.ScoreResult(
            reward=float(out["reward"][i]), components=sub(pb.RewardComponents),
            parsed=pb.Gains(**{g: float(parsed[f"parsed_{g}"][i]) for g in ("kp", "ki", "kd")}),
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
    parsed = {f"parsed_{g}": doubles() for g in ("kp", "ki", "kd")}
    groups = rng.choice(["", "g0", "grüppe-1", "x" * 300], n)
    return out, parsed, list(groups)


@pytest.mark.parametrize("n", [0, 1, 7, 1000])
def test_score_response_matches_item_by_item_messages(n):
    rng = np.random.default_rng(n)
    out, parsed, groups = _random_output(n, rng)
    sim = pb.SimSettings(sim_time=4000.0, n_samples=40001, setpoint=1.0, y_bound=3.0,
                         dtype="float64", max_theta=200.0)
    crit = pb.CriteriaSettings()
    fast = convert.score_response_from_columns(out, parsed, groups, reward_version="v1",
                                               sim=sim, criteria=crit)
    ref = _reference_response(out, parsed, groups, "v1", sim, crit)
    # Byte-equal canonical serialisations: every field value equal, NaN bits included.
    assert fast.SerializeToString(deterministic=True) == ref.SerializeToString(deterministic=True)
    assert len(fast.results) == n


def test_varints_of_one_width_decode_to_their_values():
    values = np.array([0, 1, 127, 128, 300, 2**31, 2**62, -1, -(2**40)], np.int64)
    rows = wire.embedded(4, wire.scalar_rows(pb.Metrics.DESCRIPTOR, {
        **{f.name: np.zeros(len(values)) for f in pb.Metrics.DESCRIPTOR.fields},
        "crossings": values}, len(values)))
    assert rows.shape[1] == rows[0].size  # one width for every row
    data = wire.repeated_messages(1, np.zeros((len(values), 0), np.uint8),
                                  [bytes(r) for r in rows])
    got = [r.metrics.crossings for r in pb.ScoreResponse.FromString(data).results]
    assert got == values.tolist()


def test_varint_is_minimal():
    assert wire.varint(0) == b"\x00" and wire.varint(127) == b"\x7f"
    assert wire.varint(300) == b"\xac\x02"
    assert wire.varint(-1) == b"\xff" * 9 + b"\x01"


def test_non_scalar_fields_are_refused():
    with pytest.raises(TypeError, match="components"):
        wire.scalar_rows(pb.ScoreResult.DESCRIPTOR, {}, 1, ["components"])

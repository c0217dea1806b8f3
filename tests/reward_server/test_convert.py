"""convert.py: columns <-> messages, and the validation of malformed requests."""

import math

import numpy as np
import pytest

from reward_server import convert
from reward_server.proto import reward_pb2 as pb

LIMITS = convert.Limits(max_items=8, max_theta=200.0)


def _columns(n=4):
    return dict(
        system=["fopdt", "sopdt", "fopdt", "sopdt"][:n],
        k=np.array([1.0, 2.0, 0.5, 1.5])[:n],
        t=np.array([10.0, np.nan, 3.0, np.nan])[:n],
        tau1=np.array([np.nan, 5.0, np.nan, 2.0])[:n],
        tau2=np.array([np.nan, 1.0, np.nan, 0.5])[:n],
        theta=np.array([1.0, 0.0, 200.0, 3.0])[:n],
        kp=np.array([1.0, 0.5, 0.2, 2.0])[:n],
        ki=np.array([0.1, 0.05, 0.02, 0.3])[:n],
        kd=np.array([0.0, 0.5, 0.1, 0.0])[:n],
    )


def test_round_trip_gains_and_completions():
    cols = _columns()
    req = convert.score_request_from_columns(
        **cols,
        prev_iae=np.array([12.0, np.nan, 3.5, 0.0]),
        completion=[None, "Kp=1, Ki=0.1, Kd=0", None, "nonsense"],
        truncated=[False, True, False, False],
        group_id=["a", "a", "b", "b"],
    )
    assert [it.WhichOneof("candidate") for it in req.items] == [
        "gains",
        "completion",
        "gains",
        "completion",
    ]
    assert req.items[1].completion.truncated and not req.items[3].completion.truncated
    assert not req.items[1].HasField("prev_iae") and req.items[3].HasField("prev_iae")
    back = convert.columns_from_score_request(
        pb.ScoreRequest.FromString(req.SerializeToString()), LIMITS
    )
    assert list(back["system"]) == cols["system"]
    for name in ("k", "theta", "kp", "ki", "kd"):
        np.testing.assert_array_equal(back[name], cols[name])
    # Unused time constants become NaN whatever was sent.
    np.testing.assert_array_equal(back["t"], [10.0, np.nan, 3.0, np.nan])
    np.testing.assert_array_equal(back["tau1"], [np.nan, 5.0, np.nan, 2.0])
    np.testing.assert_array_equal(back["tau2"], [np.nan, 1.0, np.nan, 0.5])
    np.testing.assert_array_equal(back["prev_iae"], [12.0, np.nan, 3.5, 0.0])
    assert list(back["completion"]) == [None, "Kp=1, Ki=0.1, Kd=0", None, "nonsense"]
    assert list(back["truncated"]) == [False, True, False, False]
    assert back["group_id"] == ["a", "a", "b", "b"]


def test_client_side_refuses_unknown_systems_and_ragged_columns():
    cols = _columns()
    with pytest.raises(ValueError, match=r"system\[2\] = 'foo'"):
        convert.score_request_from_columns(
            **{**cols, "system": ["fopdt", "sopdt", "foo", "sopdt"]}
        )
    with pytest.raises(ValueError, match="column 'kd' has 3 rows, expected 4"):
        convert.score_request_from_columns(**{**cols, "kd": cols["kd"][:3]})


def _request(**edits):
    """A valid 3-item request, then one item edited: edits = {index: fn(item)}."""
    req = convert.score_request_from_columns(**_columns(3))
    for i, fn in edits.items():
        fn(req.items[int(i)])
    return req


def _set(path, value):
    def edit(item):
        obj = item
        *parents, last = path.split(".")
        for p in parents:
            obj = getattr(obj, p)
        setattr(obj, last, value)

    return edit


BAD_REQUESTS = [
    # (request factory, expected text in the message)
    (lambda: pb.ScoreRequest(), "items: request has no items"),
    (
        lambda: convert.score_request_from_columns(
            **{
                k: (v * 3 if isinstance(v, list) else np.tile(v, 3))
                for k, v in _columns().items()
            }
        ),
        "items: request has 12 items, more than the limit of 8",
    ),
    (
        lambda: _request(**{"1": _set("process.k", math.nan)}),
        "items[1].process.k: nan must be finite and > 0",
    ),
    (
        lambda: _request(**{"0": _set("process.k", -2.0)}),
        "items[0].process.k: -2.0 must be finite and > 0",
    ),
    (
        lambda: _request(**{"0": _set("process.k", 0.0)}),
        "items[0].process.k: 0.0 must be finite and > 0",
    ),
    (
        lambda: _request(**{"2": _set("process.t", 0.0)}),
        "items[2].process.t: 0.0 must be finite and > 0",
    ),
    (
        lambda: _request(**{"0": _set("process.t", math.inf)}),
        "items[0].process.t: inf must be finite and > 0",
    ),
    (
        lambda: _request(**{"1": _set("process.tau1", -1.0)}),
        "items[1].process.tau1: -1.0 must be finite and > 0",
    ),
    (
        lambda: _request(**{"1": _set("process.tau2", 0.0)}),
        "items[1].process.tau2: 0.0 must be finite and > 0",
    ),
    (
        lambda: _request(**{"2": _set("process.theta", -0.5)}),
        "items[2].process.theta: -0.5 must be finite and >= 0",
    ),
    (
        lambda: _request(**{"0": _set("process.theta", math.nan)}),
        "items[0].process.theta: nan must be finite and >= 0",
    ),
    (
        lambda: _request(**{"2": _set("process.theta", 200.5)}),
        "items[2].process.theta: 200.5 s is beyond the configured maximum dead time 200.0 s",
    ),
    (
        lambda: _request(**{"1": _set("process.type", pb.PROCESS_TYPE_UNSPECIFIED)}),
        "items[1].process.type: PROCESS_TYPE_UNSPECIFIED is not a process type",
    ),
    (
        lambda: _request(**{"1": lambda it: it.ClearField("process")}),
        "items[1].process: missing",
    ),
    (
        lambda: _request(**{"2": lambda it: it.ClearField("candidate")}),
        "items[2].candidate: no candidate: set exactly one of 'completion' or 'gains'",
    ),
    (
        lambda: _request(**{"0": _set("current.ki", math.inf)}),
        "items[0].current.ki: inf must be finite",
    ),
    (
        lambda: _request(**{"1": _set("prev_iae", -1.0)}),
        "items[1].prev_iae: -1.0 must be finite and >= 0",
    ),
    (
        lambda: _request(**{"1": _set("prev_iae", math.nan)}),
        "items[1].prev_iae: nan must be finite and >= 0",
    ),
    (
        lambda: _request(**{"2": _set("prev_iae", math.inf)}),
        "items[2].prev_iae: inf must be finite and >= 0",
    ),
]


@pytest.mark.parametrize("factory, message", BAD_REQUESTS)
def test_malformed_requests_name_the_item_and_field(factory, message):
    with pytest.raises(convert.RequestError) as info:
        convert.columns_from_score_request(factory(), LIMITS)
    assert message in str(info.value)


def test_bad_candidates_are_not_request_errors():
    # Negative or non-finite candidate gains and unparseable text are scored, not refused.
    req = _request(**{"0": _set("gains.kp", -1.0), "1": _set("gains.ki", math.nan)})
    req.items[2].completion.text = "I cannot tune this loop."
    cols = convert.columns_from_score_request(req, LIMITS)
    assert cols["kp"][0] == -1.0 and math.isnan(cols["ki"][1])
    assert cols["completion"][2] == "I cannot tune this loop."


def _fake_output(n):
    rng = np.random.default_rng(0)
    out = {}
    for name in convert.METRIC_COLUMNS:
        if name in convert.BOOL_COLUMNS:
            out[name] = rng.random(n) > 0.5
        elif name in convert.INT_COLUMNS:
            out[name] = rng.integers(0, 9, n)
        elif name in convert.STR_COLUMNS:
            out[name] = np.array(["", "divergent", "parse_error"][:n], dtype=object)
        else:
            out[name] = rng.normal(size=n)
    out["settling_time"][0] = np.nan
    return out


def test_score_response_round_trip_keeps_values_and_dtypes():
    out = _fake_output(3)
    out.update({f"scored_{g}": np.array([1.0, np.nan, 2.0]) for g in ("kp", "ki", "kd")})
    sim = pb.SimSettings(
        sim_time=400.0,
        n_samples=4001,
        setpoint=1.0,
        y_bound=3.0,
        dtype="float64",
        max_theta=200.0,
    )
    resp = convert.score_response_from_columns(
        out,
        ["g0", "g1", "g2"],
        reward_version="v-test",
        sim=sim,
        criteria=pb.CriteriaSettings(),
    )
    resp = pb.ScoreResponse.FromString(resp.SerializeToString())
    assert [r.status for r in resp.results] == [
        pb.ITEM_STATUS_SUCCESS if out["success"][0] else pb.ITEM_STATUS_SAFE,
        pb.ITEM_STATUS_UNSAFE,
        pb.ITEM_STATUS_UNSAFE,
    ]
    assert [r.safe for r in resp.results] == [True, False, False]
    assert [r.group_id for r in resp.results] == ["g0", "g1", "g2"]
    back = convert.result_columns(resp.results)
    assert list(back) == list(convert.METRIC_COLUMNS)
    for name in convert.METRIC_COLUMNS:
        assert (
            back[name].dtype == np.asarray(out[name]).dtype
            or name in convert.STR_COLUMNS
        ), name
        np.testing.assert_array_equal(back[name], out[name], err_msg=name)
    np.testing.assert_array_equal(
        convert.parsed_columns(resp)["parsed_ki"], [1.0, np.nan, 2.0]
    )
    settings = convert.settings_dict(resp.sim, resp.criteria)
    assert settings["sim.n_samples"] == 4001 and settings["sim.dtype"] == "float64"


def test_output_columns_match_jaxsim():
    jaxsim = pytest.importorskip("jaxsim")
    assert convert.INPUT_COLUMNS + convert.METRIC_COLUMNS == tuple(
        jaxsim.OUTPUT_COLUMNS
    )
    assert convert.REWARD_VERSION == jaxsim.REWARD_VERSION
    import importlib

    ev = importlib.import_module("jaxsim.evaluate")

    assert convert.OPTIONAL_INPUT_COLUMNS == ev.OPTIONAL_INPUT_COLUMNS
    assert convert.METRIC_COLUMNS == ev.RESULT_COLUMNS


def test_echoed_inputs_are_built_like_jaxsim():
    cols = _columns()
    echoed = convert.echo_inputs(
        **{**cols, "k": [1, 2, 3, 4], "t": None},
        prev_iae=[None, 1.0, "", 2],
        completion=["a", None, "b", None],
        truncated=[True, None, "false", 0],
    )
    assert echoed["system"].dtype == object and echoed["k"].dtype == np.int64
    assert np.isnan(echoed["t"]).all()
    np.testing.assert_array_equal(echoed["prev_iae"], [np.nan, 1.0, np.nan, 2.0])
    assert echoed["truncated"].tolist() == [True, False, False, False]
    assert list(echoed) == list(convert.INPUT_COLUMNS) + [
        "prev_iae",
        "completion",
        "truncated",
    ]

"""The frozen case pools, their hashes and the process distance."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from benchmark import cases as C


def test_frozen_pools_load():
    ev = C.load_cases("evaluation")
    assert len(ev) == 200
    assert sum(c.system == "fopdt" for c in ev) == 100
    assert len(C.load_cases("evaluation", "sopdt")) == 100
    assert len(C.load_cases("demonstration")) == 20
    c = ev[0]
    # first row of evaluation_cases.csv (Table S3 group 1)
    assert (c.case_id, c.system, c.k, c.t, c.theta) == ("first_order_000001", "fopdt", 0.257886, 109.77, 77.91)
    assert math.isnan(c.tau1) and c.init_kp == 9.5017 and c.fault_type == "p_high"
    assert c.reference["init_iae"] == pytest.approx(307.69291727857535, rel=1e-15)
    assert c.reference["imc_settled"] is True and c.reference["init_crossings"] == 8
    s = C.load_cases("evaluation", "sopdt")[0]
    assert s.tc == pytest.approx(s.tau1 + s.tau2)


def test_case_hash_is_sha256_of_documented_content():
    c = C.load_cases("evaluation")[0]
    # The canonical content written out by hand from the module docstring.
    text = ('{"init_kd":"85.1306","init_ki":"0.0199085","init_kp":"9.5017","k":"0.257886",'
            '"system":"fopdt","t":"109.77","theta":"77.91"}')
    assert C.canonical_content(c) == text
    assert c.case_hash == hashlib.sha256(text.encode()).hexdigest()


def test_hashes_are_unique_and_pools_disjoint():
    ev = C.load_cases("evaluation")
    demo = C.load_cases("demonstration")
    h_ev = {c.case_hash for c in ev}
    assert len(h_ev) == 200
    assert not h_ev & {c.case_hash for c in demo}
    # case_id labels collide between the pools; the hash tells the cases apart
    assert {c.case_id for c in ev} & {c.case_id for c in demo}


def test_hash_ignores_labels_but_not_content():
    import dataclasses

    c = C.load_cases("evaluation")[5]
    assert dataclasses.replace(c, case_id="x", group=99, severity="mild").case_hash == c.case_hash
    assert dataclasses.replace(c, init_kp=c.init_kp * (1 + 1e-15)).case_hash != c.case_hash


def test_write_read_round_trip(tmp_path):
    ev = C.load_cases("evaluation")[:5] + C.load_cases("evaluation", "sopdt")[:5]
    p = tmp_path / "pool.csv"
    C.write_cases(p, ev)
    back = C.read_cases(p)
    assert [c.case_hash for c in back] == [c.case_hash for c in ev]
    assert back[0].reference == ev[0].reference
    assert p.read_text().splitlines()[0].split(",") == list(C.CSV_COLUMNS)


def test_bad_input_names_field(tmp_path):
    with pytest.raises(ValueError, match="systems"):
        C.load_cases("evaluation", "third_order")
    with pytest.raises(ValueError, match="pool"):
        C.load_cases("no_such_pool")
    ev = C.load_cases("evaluation")[:1]
    p = tmp_path / "bad.csv"
    C.write_cases(p, ev)
    p.write_text(p.read_text().replace(",109.77,", ",-109.77,"))
    with pytest.raises(ValueError, match="field t must be positive"):
        C.read_cases(p)


def test_published_pools_hold_96_and_94_distinct_processes():
    ev = C.load_cases("evaluation")
    f = C.process_coordinates(ev, "fopdt")
    s = C.process_coordinates(ev, "sopdt")
    assert len(np.unique(f, axis=0)) == 96
    assert len(np.unique(s, axis=0)) == 94
    # every coordinate of the frozen processes lies inside the unit cube of S3.1's ranges
    assert f.min() >= 0 and f.max() <= 1 and s.min() >= 0 and s.max() <= 1


def test_nearest_distance_against_loop():
    rng = np.random.default_rng(0)
    x, ref = rng.random((7, 3)), rng.random((11, 3))
    want = [min(math.dist(a, b) for b in ref) for a in x]
    np.testing.assert_allclose(C.nearest_distance(x, ref), want, rtol=1e-12)
    assert np.isinf(C.nearest_distance(x, np.zeros((0, 3)))).all()

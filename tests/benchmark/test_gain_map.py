"""examples/gain_map.py: a small grid end to end, and its input validation."""

import numpy as np
import pytest

from tests.helpers import load_example


def _example():
    return load_example("gain_map")


def test_gain_map_writes_a_png(tmp_path, capsys):
    import matplotlib.image

    out = tmp_path / "map.png"
    rc = _example().main(["--grid", "8", "--sim-time", "400", "--n-samples", "4001",
                          "--out", str(out)])
    assert rc == 0
    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert float(np.std(img[..., :3])) > 0.05  # not a blank canvas
    text = capsys.readouterr().out
    assert "first_order_000018: 64 lanes (8 x 8)" in text
    assert "s wall" in text


def test_gain_map_grid_covers_imc_gains():
    mod = _example()
    kp, ki = mod.gain_grid((2.0, 0.01, 5.0), grid=9, span=1.0)
    np.testing.assert_allclose([kp[0], kp[4], kp[-1]], [0.2, 2.0, 20.0])
    np.testing.assert_allclose([ki[0], ki[4], ki[-1]], [0.001, 0.01, 0.1])


@pytest.mark.parametrize("argv, message", [
    (["--grid", "1"], "--grid must be >= 2"),
    (["--k", "0.5", "--theta", "3"], "either --t (FOPDT) or --tau1 and --tau2"),
    (["--k", "-1", "--t", "10", "--theta", "3"], "--k must be a finite number > 0"),
    (["--case", "no_such_case"], "no case_id 'no_such_case'"),
])
def test_gain_map_rejects_bad_input(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        _example().main(argv)
    err = capsys.readouterr().err + str(exc.value.code)
    assert message in err

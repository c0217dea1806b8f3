"""examples/loop_options.py: a short horizon end to end (PNG and table), and its
input validation."""

import numpy as np
import pytest

from tests.helpers import load_example


def _example():
    return load_example("loop_options")


def test_loop_options_example_writes_a_png_and_a_table(tmp_path, capsys):
    import matplotlib.image

    out = tmp_path / "loops.png"
    rc = _example().main(["--sim-time", "1000", "--n-samples", "10001", "--out", str(out)])
    assert rc == 0
    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 400 and img.shape[1] > 400
    assert float(np.std(img[..., :3])) > 0.05  # not a blank canvas
    lines = capsys.readouterr().out.splitlines()
    rows = {line[:44].strip(): line[44:].split() for line in lines[2:7]}
    assert list(rows) == ["paper loop (S2)", "u in [0, 1.2 r/K], anti-windup",
                          "u in [0, 1.2 r/K], no anti-windup", "load -0.3 r/K at 500 s",
                          "measurement noise 0.01 r"]
    iae = {label: float(cells[0]) for label, cells in rows.items()}
    # Each option changes the loop; the load (a lasting disturbance) costs IAE.
    assert len(set(iae.values())) == 5
    assert iae["load -0.3 r/K at 500 s"] > iae["paper loop (S2)"]


@pytest.mark.parametrize("argv, message", [
    (["--u-max", "0.9"], "--u-max must be a finite number > 1"),
    (["--noise-std", "-1"], "--noise-std must be a finite number >= 0"),
    (["--load-time", "5000"], "--load-time must lie in [0, --sim-time)"),
])
def test_loop_options_example_rejects_bad_input(argv, message, capsys):
    with pytest.raises(SystemExit):
        _example().main(argv)
    assert message in capsys.readouterr().err


def test_loop_options_example_names_an_unknown_case():
    with pytest.raises(SystemExit, match="no case_id 'nope'"):
        _example().main(["--case", "nope", "--sim-time", "100", "--n-samples", "1001"])

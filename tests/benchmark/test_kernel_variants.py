"""``python -m benchmark.perf.kernel_variants`` on a short horizon: every variant is
compiled and timed (the loop options too), and the variants that only reorganise the
work give the shipped kernel's results bit for bit. Speeds are printed by the script, never asserted."""

from benchmark.perf import kernel_variants


def test_every_variant_is_measured_and_the_exact_ones_agree(capsys):
    assert kernel_variants.main(["--sim-time", "20", "--n-samples", "201", "--repeats", "1",
                                 "--lanes", "16"]) == 0
    rows = {}
    for line in capsys.readouterr().out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0] not in ("variant", "---"):
            rows[cells[0]] = cells
    assert set(rows) == {"shipped", "fresh sample arrays", "tail sum in every chunk",
                         "no validity check", "unrolled steps", "chunks of 16", "chunks of 32",
                         "actuator limits", "load disturbance", "measurement noise"}
    for label in ("fresh sample arrays", "tail sum in every chunk"):
        assert rows[label][4] == "yes", label
    for label in ("actuator limits", "load disturbance", "measurement noise"):
        assert rows[label][4] == "n/a", label  # another loop: nothing to compare
    assert all(float(r[1]) > 0 for r in rows.values())

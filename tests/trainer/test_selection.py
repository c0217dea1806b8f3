"""Checkpoint selection order of S4: Pass@1, mean R_iae, mean reward, lower KL."""

import pytest

from trainer.selection import (
    CheckpointSelector,
    ValidationSummary,
    is_better,
    load_state,
    save_state,
    select,
    summarize,
)


def S(step, p, iae, r, kl):
    return ValidationSummary(step=step, pass_at_1=p, mean_r_iae=iae, mean_reward=r, kl=kl, n_cases=200)


BASE = S(0, 0.50, 0.20, 0.40, 0.0)


@pytest.mark.parametrize(
    "cand, better",
    [
        (S(50, 0.51, -1.0, -1.0, 9.0), True),  # Pass@1 dominates everything below it
        (S(50, 0.49, 1.0, 1.0, 0.0), False),
        (S(50, 0.50, 0.21, -1.0, 9.0), True),  # tie on Pass@1: R_iae decides
        (S(50, 0.50, 0.19, 1.0, 0.0), False),
        (S(50, 0.50, 0.20, 0.41, 9.0), True),  # tie on both: reward decides
        (S(50, 0.50, 0.20, 0.39, 0.0), False),
        (S(50, 0.50, 0.20, 0.40, 0.0), False),  # a full tie keeps the incumbent
        (S(50, 0.50, 0.20, 0.40, 0.01), False),  # higher KL loses the last tie-break
    ],
)
def test_lexicographic_order(cand, better):
    assert is_better(cand, BASE) is better


def test_kl_breaks_ties_between_checkpoints():
    assert is_better(S(100, 0.5, 0.2, 0.4, 0.02), S(50, 0.5, 0.2, 0.4, 0.03))


def test_step0_kept_unless_beaten_and_history_round_trip(tmp_path):
    sel = CheckpointSelector()
    with pytest.raises(ValueError, match="step-0"):
        sel.offer(S(50, 0.6, 0, 0, 0))
    assert sel.offer(BASE)
    assert not sel.offer(S(50, 0.45, 0.3, 0.5, 0.01))
    assert sel.selected_step == 0
    assert sel.offer(S(100, 0.545, 0.33, 0.5, 0.04))
    assert not sel.offer(S(150, 0.545, 0.33, 0.5, 0.05))
    assert sel.selected_step == 100
    save_state(sel, tmp_path)
    back = load_state(tmp_path)
    assert back == sel
    assert select(sel.history).step == 100


def test_summarize_from_server_columns():
    s = summarize(50, [True, False, True, True], [0.5, -0.5, 0.0, 1.0], [0.9, -1.0, 0.6, 0.7], kl=0.03)
    assert s.pass_at_1 == 0.75 and s.mean_r_iae == 0.25 and s.mean_reward == pytest.approx(0.3)
    assert s.n_cases == 4 and s.kl == 0.03
    with pytest.raises(ValueError, match="non-empty"):
        summarize(0, [], [], [], 0.0)

"""The adaptive-KL rule of S4, checked against a hand-written loop of the same rule."""

import math
from types import SimpleNamespace

import pytest

from trainer.kl_control import (
    AdaptiveKLCallback,
    AdaptiveKLController,
    KLRule,
    load_state,
    save_state,
)


def _reference(kls, beta=0.10):
    """Plain transcription of S4: EMA 0.1, adjust every 10 steps, emergency after 25."""
    ema, above, out = None, 0, []
    for k, d in enumerate(kls, start=1):
        ema = d if ema is None else 0.9 * ema + 0.1 * d
        if k % 10 == 0:
            if ema > 0.10:
                beta = min(beta * 1.5, 1.0)
            elif ema < 0.025:
                beta = max(beta / 1.5, 0.02)
        above = above + 1 if ema > 0.20 else 0
        out.append((ema, beta, above >= 25))
    return out


@pytest.mark.parametrize(
    "kls",
    [
        [0.0] * 60,  # no drift: beta decays to its floor
        [0.5] * 60,  # large drift: beta grows to its ceiling, emergency at step 25
        [0.05] * 40,  # inside the band: beta never moves
        [0.01 * (k % 7) for k in range(80)],
        [0.3 if 20 <= k < 40 else 0.0 for k in range(100)],
    ],
)
def test_controller_matches_reference(kls):
    ctrl = AdaptiveKLController(0.10, KLRule())
    for k, (d, (ema, beta, emergency)) in enumerate(zip(kls, _reference(kls)), start=1):
        dec = ctrl.update(d, k)
        assert math.isclose(dec.ema, ema, rel_tol=0, abs_tol=1e-15)
        assert math.isclose(dec.beta, beta, rel_tol=1e-15)
        assert dec.emergency == emergency


def test_beta_changes_only_on_multiples_of_ten_and_stays_in_bounds():
    ctrl = AdaptiveKLController(0.10)
    betas = [ctrl.update(0.0, k).beta for k in range(1, 101)]
    assert betas[:9] == [0.10] * 9
    assert betas[9] == pytest.approx(0.10 / 1.5)
    assert min(betas) == pytest.approx(0.02)
    assert all(b == betas[k - 1] for k, b in enumerate(betas) if (k + 1) % 10 and k > 0)
    ctrl = AdaptiveKLController(0.10)
    betas = [ctrl.update(5.0, k).beta for k in range(1, 101)]
    assert max(betas) == 1.0 and betas[9] == pytest.approx(0.15)


def test_emergency_needs_25_consecutive_steps():
    ctrl = AdaptiveKLController(0.10)
    flags = [ctrl.update(1.0, k).emergency for k in range(1, 25)]
    ctrl.update(0.0, 25)  # EMA = 0.9 > 0.2 still: counts
    assert not any(flags)
    ctrl2 = AdaptiveKLController(0.10)
    seq = [1.0] * 24 + [0.0] * 30  # EMA falls below 0.2 only after ~15 zero steps
    res = [ctrl2.update(d, k).emergency for k, d in enumerate(seq, start=1)]
    assert res.index(True) == 24  # step 25: EMA 0.9 > 0.2 for 25 steps in a row


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="initial beta"):
        AdaptiveKLController(2.0)
    with pytest.raises(ValueError, match="not finite"):
        AdaptiveKLController(0.1).update(float("nan"), 1)
    with pytest.raises(ValueError, match="low"):
        KLRule(low=0.2, high=0.1)


def test_state_round_trip(tmp_path):
    ctrl = AdaptiveKLController(0.10)
    for k in range(1, 31):
        ctrl.update(0.3, k)
    save_state(ctrl, tmp_path)
    back = load_state(tmp_path)
    assert back.state == ctrl.state and back.rule == ctrl.rule
    assert back.update(0.3, 31) == ctrl.update(0.3, 31)


def test_callback_sets_beta_and_stops_on_emergency(tmp_path):
    trainer = SimpleNamespace(beta=None)
    cb = AdaptiveKLCallback(AdaptiveKLController(0.10, KLRule(emergency_steps=3)))
    cb.bind(lambda b: setattr(trainer, "beta", b))
    assert trainer.beta == 0.10
    args = SimpleNamespace(output_dir=str(tmp_path))
    for step in range(1, 11):
        state = SimpleNamespace(global_step=step, log_history=[{"step": step}], is_world_process_zero=True)
        control = SimpleNamespace(should_save=False, should_training_stop=False)
        cb.on_log(args, state, control, logs={"kl": 0.0, "loss": 1.0})
        cb.on_log(args, state, control, logs={"eval_loss": 1.0})  # no kl: ignored
        assert not control.should_training_stop
    assert trainer.beta == pytest.approx(0.10 / 1.5)
    assert state.log_history[-1]["beta_next"] == trainer.beta
    for step in range(11, 14):
        state = SimpleNamespace(global_step=step, log_history=[], is_world_process_zero=True)
        control = SimpleNamespace(should_save=False, should_training_stop=False)
        cb.on_log(args, state, control, logs={"kl": 10.0})
    assert control.should_save and control.should_training_stop and cb.stopped_by_emergency

"""The benchmark's FLOP count, by hand, and its timings running (the benchmark itself is a command, never a
timed test)."""

import math

import pytest

from aqrr.bench import gradient_step_rate, update_flops
from aqrr.config import PRESETS, preset


def test_update_flops_by_hand():
    forward = 2 * 128 * (10 * 64 + 64 * 64 + 64 * 5)  # one pass over a batch of 128
    backward = 2 * forward - 2 * 128 * 10 * 64  # weight and input gradients, none for the observations
    act = 2 * 1 * (10 * 64 + 64 * 64 + 64 * 5)
    # ddqn: act + online forward + backward + online on s' (argmax) + one target pass
    assert update_flops(preset("ddqn")) == act + forward + backward + forward + forward
    # aqrr averages K = 5 target snapshots: four more passes
    assert update_flops(preset("aqrr")) == update_flops(preset("ddqn")) + 4 * forward
    # the gradient step alone: the same without acting's one-row forward
    assert update_flops(preset("aqrr"), acting=False) == update_flops(preset("aqrr")) - act


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_gradient_step_timing_runs_every_preset(name):
    # A smoke check (a rate is never asserted): the fixed batch must carry what each selection's learn reads,
    # e.g. the classified pools' routing; ecms_ddqn once failed here for want of it.
    assert math.isfinite(gradient_step_rate(name, E=2, steps=1))

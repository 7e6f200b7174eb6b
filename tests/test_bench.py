"""The benchmark's FLOP count, by hand (the benchmark itself is a command, never a timed test)."""

from aqrr.bench import update_flops
from aqrr.config import preset


def test_update_flops_by_hand():
    forward = 2 * 128 * (10 * 64 + 64 * 64 + 64 * 5)  # one pass over a batch of 128
    backward = 2 * forward - 2 * 128 * 10 * 64  # weight and input gradients, none for the observations
    act = 2 * 1 * (10 * 64 + 64 * 64 + 64 * 5)
    # ddqn: act + online forward + backward + online on s' (argmax) + one target pass
    assert update_flops(preset("ddqn")) == act + forward + backward + forward + forward
    # aqrr averages K = 5 target snapshots: four more passes
    assert update_flops(preset("aqrr")) == update_flops(preset("ddqn")) + 4 * forward

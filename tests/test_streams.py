"""Per-seed random streams: SplitMix64's known output, independence from batch-mates, checkpointing."""

import numpy as np
import torch

from aqrr.learning.streams import SeedStreams


def test_splitmix64_reference_output():
    # Vigna's splitmix64.c from state 0: the first output is 0xE220A8397B1DCDAF; we keep its top 53 bits.
    s = SeedStreams([0])
    s.state[:] = 0
    u = s.uniform(1)[0, 0].item()
    assert u == (0xE220A8397B1DCDAF >> 11) * 2.0**-53


def test_a_seed_draws_the_same_whatever_else_draws():
    together = SeedStreams([5, 6, 7])
    alone = SeedStreams([6])
    # Seed 6 is row 1 of `together`: the other rows draw more or less, or sit some draws out.
    a1 = together.uniform(4)
    b1 = alone.uniform(4)
    a2 = together.uniform(3, rows=torch.tensor([2, 1]))
    b2 = alone.uniform(3)
    a3 = together.uniform(2, drawing=np.array([True, False, True]))  # seed 6 sits out: zeros, no advance
    a4 = together.uniform(5, rows=torch.tensor([1]))
    b4 = alone.uniform(5)
    assert torch.equal(a1[1], b1[0]) and torch.equal(a2[1], b2[0]) and torch.equal(a4[0], b4[0])
    assert (a3[1] == 0).all() and (a3[0] != 0).all()
    assert not torch.equal(a1[0], a1[1])  # different seeds, different streams


def test_uniforms_look_uniform_and_checkpoint_round_trips():
    s = SeedStreams([1, 2])
    u = s.uniform(100_000).numpy()
    assert ((u >= 0) & (u < 1)).all()
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.var() - 1 / 12) < 0.002
    assert abs(np.corrcoef(u[0], u[1])[0, 1]) < 0.02
    saved = s.state_dict()
    after = s.uniform(7)
    s.load_state_dict(saved)
    assert torch.equal(s.uniform(7), after)

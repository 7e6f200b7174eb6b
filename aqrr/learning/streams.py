"""One random stream per seed, drawn for many seeds at once.

Every random choice of the learner (ε-greedy exploration, replay sampling, the reward-prioritized fill) comes
from its seed's own stream, never from a stream shared by the batch. So a seed's training does not depend on
which other seeds share its batch or worker process: seed 7 trained alone, with seeds 0..99, or in the second
of two worker processes gives the same result (tested). A shared generator could not give that, since which
numbers a seed got would depend on how many seeds drew before it.

The stream is SplitMix64 (Steele, Lea and Flood, OOPSLA 2014; java.util.SplittableRandom's generator): the
state advances by a fixed odd constant and each output is a mix of it. Its only state is one uint64 per seed,
so drawing for any subset of seeds is one compiled loop, and a checkpoint holds the states as one array.
"""

from __future__ import annotations

import numpy as np
import torch

from aqrr.world.geometry import kernel

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@kernel
def _draw(state, which, out):
    """out[r, :] = the next uniforms [0, 1) of stream which[r]'s state, advancing it; which[r] < 0: zeros."""
    scale = 2.0**-53
    for r in range(out.shape[0]):
        e = which[r]
        if e < 0:
            out[r, :] = 0.0
            continue
        s = state[e]
        for j in range(out.shape[1]):
            s += _GAMMA
            z = s
            z = (z ^ (z >> np.uint64(30))) * _MIX1
            z = (z ^ (z >> np.uint64(27))) * _MIX2
            z = z ^ (z >> np.uint64(31))
            out[r, j] = np.float64(z >> np.uint64(11)) * scale
        state[e] = s


class SeedStreams:
    """SplitMix64 streams, one per seed, whose first state comes from the seed alone."""

    def __init__(self, seeds, device="cpu"):
        self.state = np.array(
            [np.random.SeedSequence(int(s)).generate_state(1, np.uint64)[0] for s in seeds], np.uint64
        )
        self.device = torch.device(device)

    def uniform(self, n: int, rows=None, drawing=None) -> torch.Tensor:
        """Uniforms [E', n] (float64, 53 random bits) on the device, for the seeds `rows` (a long tensor of
        seed indices, in that order; None = all). Only the rows whose seed is in `drawing` ([E] bool; None =
        all) draw and advance their streams; the others read 0. That keeps a seed's stream independent of the
        rows its batch-mates make it compute."""
        which = np.arange(len(self.state)) if rows is None else rows.cpu().numpy().astype(np.int64)
        if drawing is not None:
            drawing = drawing.cpu().numpy() if torch.is_tensor(drawing) else np.asarray(drawing)
            which = np.where(drawing[which], which, -1)
        out = np.empty((len(which), n))
        _draw(self.state, which, out)
        return torch.from_numpy(out).to(self.device)

    def state_dict(self) -> dict:
        return {"state": self.state.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.state[...] = state["state"]

"""The FLOP model of an agent-update: what `aqrr bench` divides a measured rate by for FLOP utilisation."""

from __future__ import annotations

from aqrr.learning.nets import flops_per_forward


def update_flops(
    cfg, obs_dim: int = 10, n_actions: int = 5, acting: bool = True, cache_rows: float | None = None
) -> int:
    """FLOPs of one agent-update for one seed: act (1 row; left out with acting=False, for the gradient step
    alone), online forward on s with its backward, online forward on s' (the double-Q argmax), and the K
    target snapshots' passes. The backward counts the weight gradients and the input gradients of every
    layer but the first (obs needs none).

    Without the target cache the snapshots run on the batch's s' (K passes of B rows). With it they run on
    what the cache evaluated instead, `cache_rows` net-rows per update as the learner counted them
    (Learner.cache_rows): how many depends on how full replay was, so it is measured, not assumed."""
    sizes = (obs_dim, *cfg.hidden, n_actions)
    B = cfg.batch_size
    fwd = flops_per_forward(sizes, B)
    backward = 2 * fwd - 2 * B * sizes[0] * sizes[1]
    if cfg.target_cache:
        if cache_rows is None:
            raise ValueError("with the target cache, pass the measured cache_rows per update")
        targets = flops_per_forward(sizes, 1) * cache_rows
    else:
        targets = cfg.avg_k * fwd
    return round(flops_per_forward(sizes, 1) * acting + fwd + backward + fwd + targets)

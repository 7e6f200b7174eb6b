"""Q-networks and Adam stacked over a leading seed axis E.

Each seed's MLP is a row of one flat parameter [E, P]; `unflatten` views it as weights [E, in, out] and biases
[E, 1, out], applied to inputs [E, B, in] with batched matmuls. One flat tensor keeps the optimiser and the
target copies to a handful of whole-tensor ops per step. Seeds never interact, so autograd on the sum of
per-seed losses yields each seed's own gradient, and Adam, being elementwise, updates each slice exactly as
a lone optimiser would — provided each seed keeps its own step count, which is why Adam is written out here
(torch's keeps one).
"""

from __future__ import annotations

import math

import torch


def n_params(sizes: tuple[int, ...]) -> int:
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def unflatten(flat: torch.Tensor, sizes: tuple[int, ...]) -> list[torch.Tensor]:
    """[W0, b0, W1, b1, ...] as views of flat [..., P], keeping its leading dims."""
    lead, out, at = flat.shape[:-1], [], 0
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        out.append(flat[..., at : at + a * b].view(*lead, a, b))
        at += a * b
        out.append(flat[..., at : at + b].view(*lead, 1, b))
        at += b
    return out


def flatten(params: list[torch.Tensor]) -> torch.Tensor:
    """The inverse of unflatten for stacked params with one leading dim [E, ...] -> [E, P]."""
    return torch.cat([p.reshape(p.shape[0], -1) for p in params], dim=1)


def init_params(seeds, sizes: tuple[int, ...], device="cpu") -> list[torch.Tensor]:
    """[W0, b0, W1, b1, ...] stacked over seeds. Seed s's slice depends only on s (its own generator), never
    on E or on the other seeds. The law is torch.nn.Linear's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    per_seed = []
    for s in seeds:
        g = torch.Generator().manual_seed(int(s))
        layers = []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            layers.append((torch.rand(fan_in, fan_out, generator=g) * 2 - 1) * bound)
            layers.append((torch.rand(1, fan_out, generator=g) * 2 - 1) * bound)
        per_seed.append(layers)
    return [torch.stack(group).to(device) for group in zip(*per_seed, strict=True)]


def q_values(params: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Q [..., B, A] for inputs x [..., B, in], where params carry the same leading dims as x."""
    n_layers = len(params) // 2
    for i in range(n_layers):
        w, b = params[2 * i], params[2 * i + 1]
        # baddbmm fuses the bias add in the usual [E, B, in] case; matmul broadcasts any other leading dims.
        x = torch.baddbmm(b, x, w) if x.dim() == 3 else torch.matmul(x, w) + b
        if i < n_layers - 1:
            x = torch.relu(x)
    return x


def with_ones(x: torch.Tensor) -> torch.Tensor:
    """x [..., in] with a constant 1 appended, the input that `forward` and `td_loss_grad` take."""
    return torch.cat([x, x.new_ones(*x.shape[:-1], 1)], dim=-1)


def _first_layer(flat: torch.Tensor, sizes: tuple[int, ...]) -> torch.Tensor:
    """W0 and b0 as one [n, in + 1, out] view: flat stores b0 right after W0, i.e. as W0's extra last row, so
    a ones-extended input applies the first layer and its bias in one matmul."""
    return flat[:, : (sizes[0] + 1) * sizes[1]].view(-1, sizes[0] + 1, sizes[1])


@torch.no_grad()
def forward(flat: torch.Tensor, sizes: tuple[int, ...], x1: torch.Tensor) -> torch.Tensor:
    """Q [n, B, A] of the nets flat [n, P] for ones-extended inputs x1 [n, B, in + 1] (see `with_ones`).

    q_values without autograd and with bias and ReLU applied in place on each layer's fresh output. Callers
    pass a few seeds at a time so that the activations stay in cache: at E = 100, allocating and streaming
    whole [E·K, B, 64] tensors was most of an update's time.

    One row is computed as two: torch's CPU bmm sends a single row to a matrix-vector kernel, whose rounding
    differs in the last bit. With that, a row's Q at the study's layer sizes is bitwise the same whichever
    batch it is computed in (tested), so the learner's target cache holds exactly what the uncached target
    computes. Tiny products (rows × in × out under a few hundred, toy nets only) take yet another kernel and
    may differ in the last bit."""
    if x1.shape[1] == 1:
        return forward(flat, sizes, x1.expand(-1, 2, -1))[:, :1]
    params = unflatten(flat, sizes)
    h = torch.bmm(x1, _first_layer(flat, sizes))
    for i in range(1, len(params) // 2):
        h = torch.bmm(h.relu_(), params[2 * i]).add_(params[2 * i + 1])
    return h


def td_loss_grad(
    flat: torch.Tensor, sizes: tuple[int, ...], x1: torch.Tensor, action: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared TD errors (Q(x, a) − y)² [n, B] and the gradient [n, P] of Σ_n mean_B of them, per net, for
    ones-extended inputs x1 [n, B, in + 1].

    The MLP's backward written out (batched matmuls and ReLU masks): autograd gives the same, but its graph
    bookkeeping was most of a small update's cost. Checked against autograd in tests/test_learner.py.
    """
    params = unflatten(flat, sizes)
    n_layers = len(params) // 2
    acts = [x1]  # each layer's input; post-ReLU, so that act > 0 is also the ReLU's mask
    h = torch.bmm(x1, _first_layer(flat, sizes))
    for i in range(1, n_layers):
        acts.append(h.relu_())
        h = torch.bmm(h, params[2 * i]).add_(params[2 * i + 1])
    index = action[..., None]
    err = h.gather(2, index)[..., 0] - y
    d = torch.zeros_like(h).scatter_(2, index, (err * (2.0 / err.shape[1]))[..., None])
    grads = []
    for i in reversed(range(1, n_layers)):
        grads[:0] = [torch.bmm(acts[i].transpose(1, 2), d), d.sum(1, keepdim=True)]
        # ReLU's backward as autograd computes it: one fused kernel, ~20x faster here than masked_fill_.
        d = torch.ops.aten.threshold_backward(torch.bmm(d, params[2 * i].transpose(1, 2)), acts[i], 0)
    grads.insert(0, torch.bmm(x1.transpose(1, 2), d))  # W0's gradient with b0's as its last row
    return err * err, flatten(grads)


def flops_per_forward(sizes: tuple[int, ...], rows: int) -> int:
    """Multiply-adds ×2 of one forward pass over `rows` inputs (bias adds and ReLU not counted)."""
    return 2 * rows * sum(a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


class StackedAdam:
    """Adam over stacked parameters with a per-seed step count and a per-seed on/off mask.

    Matches torch.optim.Adam (defaults, no weight decay) slice by slice. A masked-off seed's parameters and
    moments stay untouched, so a seed that has not started, or has finished, learning is frozen exactly.
    """

    def __init__(self, params: list[torch.Tensor], lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = params
        self.lr, (self.b1, self.b2), self.eps = lr, betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.steps = torch.zeros(params[0].shape[0], dtype=torch.float64, device=params[0].device)

    @torch.no_grad()
    def step(self, grads: list[torch.Tensor], active: torch.Tensor) -> None:
        """One step for the seeds in `active` [E] bool. `grads` are either [E, ...] for all seeds (the rows
        of inactive seeds are ignored) or [n_active, ...] for the active seeds only, in seed order."""
        E = len(active)
        self.steps += active.to(self.steps.dtype)
        on = torch.nonzero(active).flatten()
        off = torch.nonzero(~active).flatten()
        if 4 * len(off) <= E:
            # Few seeds frozen (the usual case): update every row in place, then put the frozen rows back,
            # which is cheaper than gathering and scattering the active ones.
            if grads[0].shape[0] != E:
                grads = [
                    g.new_zeros(p.shape).index_copy_(0, on, g)
                    for p, g in zip(self.params, grads, strict=True)
                ]
            frozen = [(p[off], m[off], v[off]) for p, m, v in zip(self.params, self.m, self.v, strict=True)]
            self._update(self.params, self.m, self.v, grads, self.steps.clamp(min=1))
            for (fp, fm, fv), p, m, v in zip(frozen, self.params, self.m, self.v, strict=True):
                p.index_copy_(0, off, fp)
                m.index_copy_(0, off, fm)
                v.index_copy_(0, off, fv)
            return
        if grads[0].shape[0] != len(on):
            grads = [g[on] for g in grads]
        rows = [[t[on] for t in ts] for ts in (self.params, self.m, self.v)]
        self._update(*rows, grads, self.steps[on])
        for ts, sub in zip((self.params, self.m, self.v), rows, strict=True):
            for t, s in zip(ts, sub, strict=True):
                t.index_copy_(0, on, s)

    def _update(self, params, ms, vs, grads, t: torch.Tensor) -> None:
        """Adam in place on stacked rows whose step counts are t [rows] (float64)."""
        dtype = params[0].dtype
        step_size = (self.lr / (1 - self.b1**t)).to(dtype)
        bc2_sqrt = (1 - self.b2**t).sqrt().to(dtype)
        for p, g, m, v in zip(params, grads, ms, vs, strict=True):
            shape = (-1,) + (1,) * (p.dim() - 1)
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            # + 1e-30: sqrt is ~15x slower on exact zeros here (weights that never got a gradient have v = 0).
            # Above v ~ 2e-23 it is lost to rounding; below, eps = 1e-8 dominates the denominator, so no
            # update moves by more than ~1e-7 of itself.
            denom = v.add(1e-30).sqrt_().div_(bc2_sqrt.view(shape)).add_(self.eps)
            p.sub_((m * step_size.view(shape)).div_(denom))

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        for dst, src in zip(self.m + self.v, state["m"] + state["v"], strict=True):
            dst.copy_(src)
        self.steps.copy_(state["steps"])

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
        self.steps += active.to(self.steps.dtype)
        t = self.steps.clamp(min=1)
        bc1 = (1 - self.b1**t).to(self.params[0].dtype)
        bc2_sqrt = (1 - self.b2**t).sqrt().to(self.params[0].dtype)
        for p, g, m, v in zip(self.params, grads, self.m, self.v, strict=True):
            shape = (-1,) + (1,) * (p.dim() - 1)
            on = active.view(shape)
            m.copy_(torch.where(on, m * self.b1 + g * (1 - self.b1), m))
            v.copy_(torch.where(on, v * self.b2 + g * g * (1 - self.b2), v))
            denom = v.sqrt() / bc2_sqrt.view(shape) + self.eps
            p.copy_(torch.where(on, p - (self.lr / bc1.view(shape)) * m / denom, p))

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        for dst, src in zip(self.m + self.v, state["m"] + state["v"], strict=True):
            dst.copy_(src)
        self.steps.copy_(state["steps"])

"""Q-networks and Adam stacked over a leading seed axis E.

Each seed's MLP is a row of one flat parameter [E, P]; `unflatten` views it as weights [E, in, out] and biases
[E, 1, out], applied to inputs [E, B, in] with batched matmuls. One flat tensor keeps the target copies to a
few whole-tensor ops per step. Seeds never interact, so the gradient of the sum of per-seed losses is each
seed's own gradient, and Adam, being elementwise, updates each slice exactly as a lone optimiser would —
provided each seed keeps its own step count, which is why StackedAdam hands torch's Adam each seed's slice as
a parameter of its own.
"""

from __future__ import annotations

import math

import torch

MIN_ROWS = 4
"""`forward` computes at least this many rows: MKL's kernels for fewer round differently (see there)."""

OUT_MIN_ROWS = 16
"""The output layer computes at least this many rows (the last row repeated, then dropped): with fewer, MKL
takes kernels that round differently in the last bit (see `_output_layer`)."""

ONE_NET_MIN_ROWS = 64
"""The output layer of a single net computes at least this many rows (see `_output_layer`)."""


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


def _at_least_rows(x: torch.Tensor, rows: int) -> torch.Tensor:
    """x [n, r, d] with its last row repeated up to `rows` rows (x itself if it has that many)."""
    if x.shape[1] >= rows:
        return x
    return torch.cat([x, x[:, -1:].expand(-1, rows - x.shape[1], -1)], dim=1)


def _output_layer(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """h @ w + b [n, rows, A] for the output layer's weight w [n, in, A] and bias b [n, 1, A], computed
    transposed, as (wᵀ hᵀ + bᵀ)ᵀ: torch's CPU bmm runs [5, 64] @ [64, 256] about twice as fast as
    [256, 64] @ [64, 16] and three times as fast as [256, 64] @ [64, 5] (0.63, 1.1 and 1.8 ms for 64 nets on
    the AMD machine). In MKL's AVX2 branch it gives the 16-column product's sums, bit for bit, for the study's
    five actions (every preset's training was compared, docs/speed.md); for CartPole's two it does not.

    Fewer than OUT_MIN_ROWS rows are computed as that many (the last row repeated), a lone net's fewer than
    ONE_NET_MIN_ROWS as that many: MKL sends narrower products to kernels that round differently, and with
    more than one thread splits a lone net's narrow product in a way that does too (seen on the AMD
    machine, with up to four threads; docs/learner.md, "Matmul rounding")."""
    rows = h.shape[1]
    h = _at_least_rows(h, ONE_NET_MIN_ROWS if h.shape[0] == 1 else OUT_MIN_ROWS)
    q = torch.baddbmm(b.transpose(1, 2), w.transpose(1, 2), h.transpose(1, 2))
    return q.transpose(1, 2)[:, :rows].contiguous()  # argmax over the transposed view ran 10x slower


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

    Fewer than MIN_ROWS rows are computed as MIN_ROWS (the last row repeated): MKL sends products of one to
    three rows to other kernels, which round differently in the last bit. With that and MKL's AVX2 branch
    (set by `import aqrr`), a row's Q at the study's layer sizes is bitwise the same whichever batch it is
    computed in (tested), so the learner's target cache holds exactly what the uncached target computes.
    Tiny products (rows × in × out under a few hundred, toy nets only) take yet another path and may differ
    in the last bit. The output layer is computed transposed (see there)."""
    if x1.shape[1] < MIN_ROWS:
        return forward(flat, sizes, _at_least_rows(x1, MIN_ROWS))[:, : x1.shape[1]]
    params = unflatten(flat, sizes)
    n_layers = len(params) // 2
    h = torch.bmm(x1, _first_layer(flat, sizes))
    for i in range(1, n_layers - 1):
        h = torch.bmm(h.relu_(), params[2 * i]).add_(params[2 * i + 1])
    return _output_layer(h.relu_(), params[-2], params[-1])


def td_loss_grad(
    flat: torch.Tensor, sizes: tuple[int, ...], x1: torch.Tensor, action: torch.Tensor, target
) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared TD errors (Q(x, a) − y)² [n, B] and the gradient [n, P] of Σ_n mean_B of them, per net, for
    ones-extended inputs x1 [n, B + B', in + 1]: the batch's B states, then B' further rows in the same
    forward pass (the learner's next states, B' = B) that get no gradient. `target` is y [n, B], or a
    function of the further rows' Q-values [n, B', A] that returns it (the double-Q target needs the online
    net's argmax on s', and the pass is one, so the online net runs once on s and s').

    The MLP's backward written out (batched matmuls and ReLU masks): autograd gives the same, but its graph
    bookkeeping was most of a small update's cost. Checked against autograd in tests/test_learner.py.
    """
    B = action.shape[1]
    params = unflatten(flat, sizes)
    n_layers = len(params) // 2
    acts = [x1[:, :B]]  # each layer's input on the batch; post-ReLU, so act > 0 is also the ReLU's mask
    h = torch.bmm(x1, _first_layer(flat, sizes))
    for i in range(1, n_layers):
        acts.append(h.relu_()[:, :B])
        if i < n_layers - 1:
            h = torch.bmm(h, params[2 * i]).add_(params[2 * i + 1])
    h = _output_layer(h, params[-2], params[-1])  # as in `forward`
    y = target(h[:, B:]) if callable(target) else target
    index = action[..., None]
    err = h[:, :B].gather(2, index)[..., 0] - y
    d = err.new_zeros(*err.shape, h.shape[2]).scatter_(2, index, (err * (2.0 / B))[..., None])
    grads = []
    for i in reversed(range(1, n_layers)):
        grads[:0] = [_weight_grad(acts[i], d), d.sum(1, keepdim=True)]
        # ReLU's backward as autograd computes it: one fused kernel, ~20x faster here than masked_fill_.
        # In place: writing a fresh tensor costs more than the pass itself at these sizes.
        d = torch.bmm(d, params[2 * i].transpose(1, 2))
        torch.ops.aten.threshold_backward.grad_input(d, acts[i], 0, grad_input=d)
    grads.insert(0, torch.bmm(acts[0].transpose(1, 2), d))  # W0's gradient with b0's as its last row
    return err * err, flatten(grads)


def _weight_grad(act: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """actᵀ d [n, in, out] for act [n, B, in] and d [n, B, out]. A narrow d (the output layer's 5 columns)
    goes as (dᵀ act)ᵀ: torch's CPU bmm runs that shape 2.5–4.5× faster. Its sums equal the plain product's
    up to rounding (bit for bit on the Intel machine, not in MKL's AVX2 branch); either way a seed's result
    is the same alone as in a batch (tested)."""
    if d.shape[2] < act.shape[2]:
        return torch.bmm(d.transpose(1, 2), act).transpose(1, 2)
    return torch.bmm(act.transpose(1, 2), d)


def flops_per_forward(sizes: tuple[int, ...], rows: int) -> int:
    """Multiply-adds ×2 of one forward pass over `rows` inputs (bias adds and ReLU not counted)."""
    return 2 * rows * sum(a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


class StackedAdam:
    """Adam over stacked parameters [E, ...] with a per-seed step count and a per-seed on/off mask.

    torch's fused Adam kernel (the one torch.optim.Adam(fused=True) runs), given each seed's slice of each
    parameter as a tensor of its own: each seed keeps its own step count (seeds start learning at different
    steps), and a seed left out of a step is not passed, so its weights and moments stay exactly as they
    were. Slice by slice this is torch.optim.Adam(fused=True) on a lone seed's net, bit for bit (tested).
    The kernel is called directly, with the moments and step counts kept here as stacked tensors: going
    through torch.optim.Adam cost more in its per-parameter Python bookkeeping (hundreds of slices) than in
    the kernel itself.
    """

    def __init__(self, params: list[torch.Tensor], lr, betas=(0.9, 0.999), eps: float = 1e-8):
        """`lr`: one learning rate, or one per seed [E] (a population's rows)."""
        self.params, self.betas, self.eps = params, betas, eps
        lrs = [float(v) for v in torch.as_tensor(lr, dtype=torch.float64).flatten().tolist()]
        self.lr = lrs * params[0].shape[0] if len(lrs) == 1 else lrs
        self.exp_avg = [torch.zeros_like(p) for p in params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in params]
        # One step count per seed (float32, as torch keeps them), shared by that seed's slices.
        self.steps = torch.zeros(params[0].shape[0], device=params[0].device)
        self._views = [
            [list(t.unbind(0)) for t in group] for group in (params, self.exp_avg, self.exp_avg_sq)
        ]
        self._step_views = list(self.steps.unbind(0))

    @torch.no_grad()
    def step(self, grads: list[torch.Tensor], active: torch.Tensor) -> None:
        """One step for the seeds in `active` [E] bool. Each of `grads` is either [E, ...] for all seeds (the
        rows of inactive seeds are ignored) or [n_active, ...] for the active seeds only, in seed order; or a
        list of such tensors that stacked along dim 0 would be one (the learner's chunks, left unstacked)."""
        on = torch.nonzero(active).flatten().tolist()
        if not on:
            return
        self.steps += active.to(self.steps.dtype)
        # The kernel takes one learning rate: one call per distinct rate among the active seeds.
        by_lr: dict[float, list[int]] = {}
        for i, e in enumerate(on):
            by_lr.setdefault(self.lr[e], []).append(i)
        g_rows_of = []
        for g in grads:
            g_rows = g.unbind(0) if torch.is_tensor(g) else [r for part in g for r in part.unbind(0)]
            g_rows_of.append(g_rows if len(g_rows) != len(self.lr) else [g_rows[e] for e in on])
        for lr, picked in by_lr.items():
            seeds = [on[i] for i in picked]
            ps, ms, vs, gs = [], [], [], []
            for p_rows, m_rows, v_rows, g_rows in zip(*self._views, g_rows_of, strict=True):
                ps += [p_rows[e] for e in seeds]
                ms += [m_rows[e] for e in seeds]
                vs += [v_rows[e] for e in seeds]
                gs += [g_rows[i] for i in picked]
            steps = [self._step_views[e] for e in seeds] * len(self.params)
            torch._fused_adam_(
                ps,
                gs,
                ms,
                vs,
                [],
                steps,
                amsgrad=False,
                lr=lr,
                beta1=self.betas[0],
                beta2=self.betas[1],
                weight_decay=0.0,
                eps=self.eps,
                maximize=False,
            )

    def state_dict(self) -> dict:
        return {"exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        for mine, saved in zip(
            self.exp_avg + self.exp_avg_sq, state["exp_avg"] + state["exp_avg_sq"], strict=True
        ):
            mine.copy_(saved)
        self.steps.copy_(state["steps"])

"""Speed and precision machinery, kept out of the scripts' maths (LeanRL's way).

The scripts define their models with plain torch modules and mark the layers whose output must stay fp32 with
`fp32`; `apply` then gives them, in one visible call from main(), what makes them fast without changing what they
compute: the CPU kernels for nn.Dropout and nn.PReLU, one affine map for a stack of linear layers, and torch.compile
with --compile. tests/test_reward_model.py and tests/test_compile.py hold each of these to the plain modules'
numbers; docs/speed.md measures what each one gains.
"""

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

_FP32_CLASSES = {}


def fp32(module: nn.Module) -> nn.Module:
    """`module` (in place) run in fp32 outside any autocast: a network's hidden layers may run in bf16, but its
    output layer does not, since a bf16 output holds 8 bits of mantissa (near Q = 100 it moves in steps of 0.5, as
    large as a step's reward). Its parameters and their names are unchanged."""
    cls = type(module)
    if not getattr(cls, "runs_in_fp32", False):
        if cls not in _FP32_CLASSES:

            def forward(self, x: torch.Tensor) -> torch.Tensor:
                with torch.autocast(x.device.type, enabled=False):
                    return cls.forward(self, x.float())

            _FP32_CLASSES[cls] = type(f"FP32{cls.__name__}", (cls,), dict(forward=forward, runs_in_fp32=True))
        module.__class__ = _FP32_CLASSES[cls]
    return module


class AffineStack(nn.Sequential):
    """Linear layers with nothing between them (the listing's deep net as written) make one affine map x A + c,
    applied as one, in fp32: A and c are the layers run on the in_dim + 1 rows [0; I], then each row costs one
    matmul instead of one per layer. The same function and gradients up to rounding (tests/test_reward_model.py)."""

    runs_in_fp32 = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = self[0].in_features
        with torch.autocast(x.device.type, enabled=False):
            h = super().forward(torch.cat([torch.zeros(1, d, device=x.device), torch.eye(d, device=x.device)]))
            return F.linear(x.float(), (h[1:] - h[0]).T, h[0])


class Dropout(nn.Dropout):
    """nn.Dropout whose CPU mask takes 16 random bits per element, four from each 64-bit draw of torch's generator
    (its CPU bernoulli_ makes one draw per element, several times slower: docs/speed.md). An element is kept with
    probability round(65536 (1 - p)) / 65536 (0.8000031 for p = 0.2) and scaled by 1 / (1 - p). Other devices use
    nn.Dropout's own kernel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or x.device.type != "cpu" or not 0 < self.p < 1:
            return super().forward(x)
        words = torch.randint(-(2**63), 2**63 - 1, (-(-x.numel() // 4),), dtype=torch.int64)  # all 64 bits random
        keep = words.view(torch.int16)[: x.numel()].view(x.shape) < round(65536 * (1 - self.p)) - 32768
        return x * keep.to(x.dtype).mul_(1 / (1 - self.p))


class PReLU(nn.PReLU):
    """nn.PReLU with one slope whose CPU backward is leaky_relu's with that slope (torch's own bf16 PReLU backward
    is over ten times slower than its forward here). The same gradients, bit for bit (tests/test_reward_model.py).
    Other devices, or one slope per channel, use nn.PReLU's own."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu" or self.weight.numel() != 1:
            return super().forward(x)
        return ScalarPReLU.apply(x, self.weight)


class ScalarPReLU(torch.autograd.Function):
    """PReLU with one slope: torch's forward; backward leaky_relu's at the slope, and the slope's gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return F.prelu(x, weight.to(x.dtype))  # the slope in x's dtype: what autocast hands nn.PReLU

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple:
        x, weight = ctx.saved_tensors
        slope = weight.to(x.dtype)
        grad_x = torch.ops.aten.leaky_relu_backward(grad, x, slope.item(), False)  # .item(): CPU only, no sync
        return grad_x, (grad * x.clamp(max=0)).sum().reshape(weight.shape).to(weight.dtype)


def is_linear_stack(module: nn.Module) -> bool:
    """A Sequential of two or more linear layers and nothing else: one affine map."""
    children = list(module.children())
    return isinstance(module, nn.Sequential) and len(children) > 1 and all(isinstance(m, nn.Linear) for m in children)


def fast_kernels(model: nn.Module) -> nn.Module:
    """`model` (in place) with the kernels above: each nn.Dropout and nn.PReLU takes its subclass's CPU kernel, each
    stack of linear layers becomes one AffineStack. Parameters, their names and their random initial values are
    untouched (the swaps change classes, not modules)."""
    for module in model.modules():
        if type(module) is nn.Dropout:
            module.__class__ = Dropout
        elif type(module) is nn.PReLU:
            module.__class__ = PReLU
        elif is_linear_stack(module):
            module.__class__ = AffineStack
    return model


def compile_methods(obj, names: tuple, **options) -> None:
    """Replaces each named method of `obj` by its torch.compile. Random draws stay eager's (fallback_random): a
    compiled run samples what an eager run samples and differs from it by float rounding only."""
    torch._inductor.config.fallback_random = True
    for name in names:
        setattr(obj, name, torch.compile(getattr(obj, name), **options))


def apply(args, agent, reward_model=None) -> None:
    """The speed-ups of a run, in place: the reward ensemble's fast kernels; with --compile the SAC losses' forward
    and backward (the fused optimiser steps stay as they are), the policy and the ensemble's forward (batches of any
    size); with --cudagraphs the compiled losses also in CUDA graphs (reduce-overhead)."""
    if reward_model is not None:
        fast_kernels(reward_model)
    if not args.compile:
        return
    compile_methods(agent, ("critic_loss", "actor_loss"), mode="reduce-overhead" if args.cudagraphs else None)
    compile_methods(agent, ("policy",))
    if reward_model is not None:
        compile_methods(reward_model, ("member_rewards",), dynamic=True)


class Adam(torch.optim.Adam):
    """torch's Adam with its fused step (one kernel over all the parameters), called with less Python around it: at
    the CPU presets torch's own step() costs several times its kernel (docs/speed.md). Once every parameter has its
    state, step() makes torch's two calls itself, the step counters' add and the fused kernel, with the same lists in
    the same order and the same hyperparameters, so the parameters and the state are torch's bit for bit
    (tests/test_speed_kernels.py); anything else (the first step, a closure, amsgrad, a grad scaler, several groups)
    goes to torch's step(). zero_grad drops the gradients (set_to_none, torch's default) without its profiler
    wrapping. state_dict and load_state_dict are torch's: checkpoints are unchanged."""

    @torch.no_grad()
    def step(self, closure=None):
        group = self.param_groups[0]
        params = [p for p in group["params"] if p.grad is not None]
        plain = closure is None and len(self.param_groups) == 1 and group["fused"] and not group["amsgrad"]
        plain = plain and not group["maximize"] and not torch.is_tensor(group["lr"]) and group["weight_decay"] == 0
        plain = plain and not group.get("capturable") and not group.get("differentiable")
        if not (plain and params and all(p in self.state for p in params)):
            return super().step(closure)
        states = [self.state[p] for p in params]
        steps = [s["step"] for s in states]
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params,
            [p.grad for p in params],
            [s["exp_avg"] for s in states],
            [s["exp_avg_sq"] for s in states],
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
        return None

    def zero_grad(self, set_to_none: bool = True) -> None:
        if not set_to_none:
            return super().zero_grad(False)
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None


def adam(params, lr: float) -> torch.optim.Adam:
    """torch Adam with its fused step: one kernel over all the parameters, and little Python (Adam above)."""
    return Adam(params, lr=lr, fused=True)


MM_ROWS = 25  # torch.cdist takes its matmul path (use_mm_for_euclid_dist_if_necessary) above this many rows


def squared_cdist(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """The squares of torch.cdist(x, ref)'s Euclidean distances as its matmul path computes them before its square
    root: the same augmented product [-2x, |x|^2, 1] [ref, 1, |ref|^2]^T, clamped at 0 (PyTorch's _euclidean_dist).
    So sqrt(squared_cdist(x, ref)) is torch.cdist(x, ref) bit for bit wherever cdist takes that path, i.e. where x
    or ref has more than MM_ROWS rows (tests/test_speed_kernels.py); below, cdist subtracts the rows directly."""
    x_norm, ref_norm = x.pow(2).sum(-1, keepdim=True), ref.pow(2).sum(-1, keepdim=True)
    x_ = torch.cat([x.mul(-2), x_norm, torch.ones_like(x_norm)], -1)
    ref_ = torch.cat([ref, torch.ones_like(ref_norm), ref_norm], -1)
    return (x_ @ ref_.mT).clamp_min_(0)


SELECT_BLOCK = 64  # columns per block of `smallest` (the fastest of 64, 128 and 256 on rows of 1k-60k columns)


def smallest(d: torch.Tensor, k: int, block: int = SELECT_BLOCK) -> torch.Tensor:
    """The k smallest values of each row of a finite 2-D d, ascending: d.topk(k, largest=False).values bit for bit,
    several times faster on the CPU for long rows. Each row's columns are cut into blocks; the k smallest values of a
    row lie in the k blocks with the smallest minima (a block holding one of them has a minimum no larger than it, and
    at most k blocks can; ties give equal values), so topk runs over those k blocks and the leftover columns only."""
    n_blocks = d.shape[1] // block
    if n_blocks <= k:
        return d.topk(k, dim=1, largest=False).values
    blocks = d[:, : n_blocks * block].unflatten(1, (n_blocks, block))  # a view: the rows' columns in blocks
    chosen = blocks.amin(-1).topk(k, dim=1, largest=False).indices
    candidates = blocks.gather(1, chosen.unsqueeze(-1).expand(-1, -1, block)).flatten(1)
    return torch.cat([candidates, d[:, n_blocks * block :]], 1).topk(k, dim=1, largest=False).values


def to_device(x, device: torch.device) -> torch.Tensor:
    """A host array on the training device. On CUDA through pinned memory without blocking: the copy is queued
    behind the work already on the stream and the host goes on, so an env step costs no round trip but the
    action's (PyTorch's pinned-memory cache keeps the block until its copy is done)."""
    x = torch.from_numpy(np.asarray(x))
    return x.pin_memory().to(device, non_blocking=True) if device.type == "cuda" else x

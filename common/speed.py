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


def adam(params, lr: float) -> torch.optim.Adam:
    """torch Adam with its fused step: one kernel over all the parameters (docs/speed.md)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def to_device(x, device: torch.device) -> torch.Tensor:
    """A host array on the training device. On CUDA through pinned memory without blocking: the copy is queued
    behind the work already on the stream and the host goes on, so an env step costs no round trip but the
    action's (PyTorch's pinned-memory cache keeps the block until its copy is done)."""
    x = torch.from_numpy(np.asarray(x))
    return x.pin_memory().to(device, non_blocking=True) if device.type == "cuda" else x

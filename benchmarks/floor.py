"""The floor of a piece of code: the matrix products it computes, recorded in one call and replayed bare.

    products = record(lambda: agent.update(*batch, update_target=True))   # every mm / addmm / bmm of one call
    floor = replay(products)       # the same products, same shapes, strides and dtypes, on fresh inputs, nothing else
    flops(products)                # 2 m n k summed: what the code must compute at the least

A matrix product here is what reaches torch's dispatcher as aten mm, addmm, bmm, baddbmm, linear (inference_mode
hands nn.Linear's product over whole) or _euclidean_dist (the matmul inside torch.cdist, replayed as its product
alone): forward and backward (autograd's products are recorded too), under no_grad or inference_mode alike. The
floor is then what the code would cost if everything but its products took no time, on the same thread, measured
in the same run (benchmarks/throughput.py --preset).
"""

import math
from typing import Callable, NamedTuple

import torch
from torch.utils._python_dispatch import TorchDispatchMode

ATEN = torch.ops.aten
PRODUCTS = (ATEN.mm.default, ATEN.addmm.default, ATEN.bmm.default, ATEN.baddbmm.default, ATEN.linear.default)
PRODUCTS += (ATEN._euclidean_dist.default,)


class Spec(NamedTuple):
    """A tensor argument's shape, strides and dtype (a product's speed depends on its layout)."""

    shape: tuple
    stride: tuple
    dtype: torch.dtype


class Product(NamedTuple):
    op: object  # the aten overload
    args: tuple  # a Spec for each tensor argument, the value of any other
    kwargs: dict


class Recorder(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.products, self.ops = [], 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        self.ops += 1
        if func in PRODUCTS:
            spec = tuple(Spec(tuple(a.shape), a.stride(), a.dtype) if torch.is_tensor(a) else a for a in args)
            self.products.append(Product(func, spec, dict(kwargs)))
        return func(*args, **kwargs)


def record(fn: Callable) -> list:
    """The matrix products of one call of fn, in order."""
    return recording(fn).products


def recording(fn: Callable) -> Recorder:
    """One call of fn under the recorder: its products, and the count of every op it dispatched (views included)."""
    recorder = Recorder()
    with recorder:
        fn()
    return recorder


def tensor(spec: Spec, device: torch.device) -> torch.Tensor:
    """Fresh normal values in the spec's layout (empty_strided: transposed and sliced views keep their strides)."""
    return torch.empty_strided(spec.shape, spec.stride, dtype=spec.dtype, device=device).normal_()


def replay(products: list, device: torch.device = torch.device("cpu")) -> Callable:
    """A function that computes exactly the products, on inputs made once: the floor of the code they came from."""
    calls = []
    for p in products:
        args = tuple(tensor(a, device) if isinstance(a, Spec) else a for a in p.args)
        if p.op is ATEN._euclidean_dist.default:  # cdist's matmul path: its product of (B, d) by (d, N) alone
            calls.append((ATEN.mm.default, (args[0], args[1].mT), {}))
        else:
            calls.append((p.op, args, p.kwargs))

    def run() -> None:
        for op, args, kwargs in calls:
            op(*args, **kwargs)

    return run


def flops(products: list) -> float:
    """2 m n k over the products (a batched product counts each matrix)."""
    total = 0.0
    for p in products:
        shapes = [a.shape for a in p.args if isinstance(a, Spec)]
        if p.op in (ATEN.linear.default, ATEN._euclidean_dist.default):  # x (..., k) by w (n, k)
            x, w = shapes[0], shapes[1]
            total += 2.0 * math.prod(x[:-1]) * x[-1] * w[0]
            continue
        a, b = (shapes[0], shapes[1]) if p.op in (ATEN.mm.default, ATEN.bmm.default) else shapes[-2:]
        batch = a[0] if len(a) == 3 else 1
        total += 2.0 * batch * a[-2] * a[-1] * b[-1]
    return total

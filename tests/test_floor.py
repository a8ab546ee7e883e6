"""benchmarks/floor.py: the matrix products of a call, recorded and replayed bare (the floors of throughput.py)."""

import sys

import torch

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import floor  # noqa: E402


def test_a_linear_layers_forward_and_backward_are_three_products_of_2_b_in_out_flops():
    layer, x = torch.nn.Linear(7, 5), torch.randn(4, 7, requires_grad=True)
    products = floor.record(lambda: layer(x).sum().backward())
    assert len(products) == 3  # y = x W^T + b; dL/dx = g W; dL/dW = g^T x
    assert floor.flops(products) == 3 * 2 * 4 * 7 * 5


def test_inference_mode_and_cdist_products_are_recorded_whole():
    layer = torch.nn.Linear(7, 5)
    with torch.inference_mode():
        products = floor.record(lambda: layer(torch.randn(2, 3, 7)))  # nn.Linear reaches the dispatcher whole
    assert [p.op for p in products] == [floor.ATEN.linear.default] and floor.flops(products) == 2 * 6 * 7 * 5
    x, ref = torch.randn(30, 4), torch.randn(100, 4)
    products = floor.record(lambda: torch.cdist(x, ref))  # above 25 rows: cdist's matrix-product path
    assert [p.op for p in products] == [floor.ATEN._euclidean_dist.default]
    assert floor.flops(products) == 2 * 30 * 4 * 100


def test_the_replay_computes_the_same_products_on_inputs_of_their_own():
    a, b = torch.randn(8, 3), torch.randn(3, 6).t().contiguous().t()  # a transposed layout, kept
    products = floor.record(lambda: a @ b)
    assert products[0].args[1].stride == b.stride()
    calls = floor.record(floor.replay(products))
    assert [(p.op, p.args) for p in calls] == [(p.op, p.args) for p in products]

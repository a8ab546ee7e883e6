"""The env-step loop reads nothing back from the training device but the action the env needs.

On a GPU every read of a device tensor on the host (.item(), .cpu(), float(t), ...) waits for all the work queued
before it, so one per step serialises the loop. This test runs a real main() of the small flag set on the CPU and
records every such read made by the script's own code or common/'s (the harness it calls), by call
site. A site reached at least once per env step
after the seed phase is a per-step read; the only one allowed is SAC.act's (the action). The CUDA half
(torch.cuda.set_sync_debug_mode, which also sees reads inside PyTorch) is tests/test_cuda.py.
"""

import collections
import sys

import torch
import tyro

from conftest import ROOT, SMALL, argv

READS = ("item", "tolist", "numpy", "cpu", "__float__", "__int__", "__bool__", "__index__", "__array__")
# the small flag set to one feedback session (step 1500) and 500 steps of SAC on r_hat after it
FLAGS = {**SMALL, "--num-train-steps": "2000", "--eval-frequency": "2000"}
POLICY_STEPS = int(FLAGS["--num-train-steps"]) - int(FLAGS["--num-seed-steps"])


def reads_by_site(monkeypatch, module, argv) -> collections.Counter:
    """Runs module.main(argv) and counts the host reads of tensors made directly from module's file or common/."""
    sites, common = collections.Counter(), str(ROOT / "common")
    for name in READS:
        original = getattr(torch.Tensor, name)

        def wrapper(self, *args, _original=original, _name=name, **kwargs):
            caller = sys._getframe(1)
            if caller.f_code.co_filename == module.__file__ or caller.f_code.co_filename.startswith(common):
                sites[(caller.f_code.co_name, caller.f_lineno, _name)] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, wrapper)
    module.main(tyro.cli(module.Args, args=argv))
    monkeypatch.undo()
    return sites


def test_the_only_host_read_per_env_step_is_the_action(tmp_path, monkeypatch):
    """pebble_uniform's loop (sac_true_reward's runs the same SAC, buffer and acting code, verbatim: the structure
    test)."""
    sys.path.insert(0, str(ROOT))
    module = __import__("pebble_uniform")
    sites = reads_by_site(monkeypatch, module, [*argv(FLAGS), "--output-dir", str(tmp_path)])
    assert sites, "no host read was recorded at all: the instrumentation is broken"
    per_step = {site for site, n in sites.items() if n >= POLICY_STEPS}
    assert {fn for fn, _, _ in per_step} == {"act"}, f"host reads once per env step or more: {sorted(per_step)}"
    others = {site: n for site, n in sites.items() if site not in per_step}
    assert max(others.values()) < POLICY_STEPS // 10, f"a host read close to once per step: {others}"

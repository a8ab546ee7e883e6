"""Size and write time of a checkpoint at the end of a full-length run, and what it costs per step.

    python benchmarks/checkpoint.py                          # walker_walk (500k buffer), quadruped_walk (1M)

Builds the objects a run checkpoints at the paper configuration, with a full replay buffer (1000-step
episodes), a full query pool and 1000 labels, writes them with the scripts' checkpoint code (atomic, fsync)
into a temporary directory, and reads them back. The cost per step is the write time spread over
--checkpoint-every steps (default 20000), given the time of one SAC-phase step.
"""

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import pebble_uniform as pu  # noqa: E402
from common import checkpoint  # noqa: E402
from common.env import DMCEnv  # noqa: E402

CPU = torch.device("cpu")


def full_state(env_name: str, steps: int) -> dict:
    env = DMCEnv(env_name, 0)
    od, ad, T = env.obs_dim, env.act_dim, env.episode_length
    args = pu.resolve(pu.Args(env=env_name))
    rng = np.random.default_rng(0)
    agent, model = pu.SAC(od, ad, args, CPU), pu.RewardEnsemble(od + ad, args, CPU)
    for _ in range(2):  # optimiser moments exist
        model.opt.zero_grad()
        model.member_rewards(torch.zeros(2, od + ad)).sum().backward()
        model.opt.step()
    buf = pu.ReplayBuffer(steps, od, ad, CPU)
    obs = torch.from_numpy(rng.normal(size=(steps, od)).astype(np.float32))
    buf.obs[:] = obs
    buf.next_obs[:-1] = obs[1:]  # consecutive transitions: next_obs is the following obs except at episode ends
    buf.next_obs[T - 1 :: T] = torch.from_numpy(rng.normal(size=(steps // T, od)).astype(np.float32))
    buf.act[:] = torch.from_numpy(rng.uniform(-1, 1, size=(steps, ad)).astype(np.float32))
    buf.size, buf.idx = steps, 0
    prefs = pu.PreferenceBuffer(1000, args.segment, od + ad, CPU)
    prefs.add(
        *(rng.normal(size=(1000, args.segment, od + ad)).astype(np.float32) for _ in range(2)), rng.integers(0, 2, 1000)
    )
    pool = pu.QueryPool(100, T, od, ad)
    pool.inputs[:] = 1.0
    agent.update(*buf.sample(args.batch_size, rng), update_target=True)
    return dict(
        agent=agent.state_dict(),
        buffer=buf.state_dict(),
        reward_model=model.state_dict(),
        reward_opt=model.opt.state_dict(),
        prefs=prefs.state_dict(),
        pool=pool.state_dict(),
        env=env.state_dict(),
    )


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--every", type=int, default=20000, help="steps between checkpoints")
    p.add_argument(
        "--step-seconds",
        type=float,
        default=0.22,
        help="one SAC-phase step (0.22 s: this CPU, benchmarks/throughput.py)",
    )
    opts = p.parse_args()
    print(
        "| env | buffer | checkpoint size | write (fsync) | read | cost per step at --every "
        f"{opts.every} and {opts.step_seconds} s/step | step time at which it is 2% |"
    )
    print("|---|---|---|---|---|---|---|")
    for env_name, steps in (("walker_walk", 500_000), ("quadruped_walk", 1_000_000)):
        state = full_state(env_name, steps)
        with tempfile.TemporaryDirectory(dir=ROOT) as d:
            writes, reads = [], []
            for _ in range(3):
                t = time.perf_counter()
                size = checkpoint.save(Path(d), state)
                writes.append(time.perf_counter() - t)
                t = time.perf_counter()
                checkpoint.load(Path(d))
                reads.append(time.perf_counter() - t)
        w, r = statistics.median(writes), statistics.median(reads)
        cost = w / (opts.every * opts.step_seconds)
        print(
            f"| {env_name} | {steps:,} | {size / 2**20:.0f} MiB | {w:.2f} s | {r:.2f} s | {100 * cost:.3f}% | "
            f"{w / (0.02 * opts.every) * 1e3:.1f} ms |"
        )
        del state


if __name__ == "__main__":
    main()

"""How long the clips of one labelling session take: both segments of `--queries` queries rendered from MuJoCo
states (EGL, 200x200) and written as mp4, as --teacher human does, on states of a random-action episode.

    python benchmarks/render_clips.py --env walker_walk --queries 20
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from common.env import DMCEnv  # noqa: E402
from common.human import CLIP_SIZE, FPS  # noqa: E402
from common.logger import write_mp4  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="walker_walk")
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--segment", type=int, default=50)
    opts = p.parse_args()
    env, rng = DMCEnv(opts.env, 0), np.random.default_rng(0)
    env.reset()
    states = []
    for _ in range(env.episode_length):
        env.step(rng.uniform(-1, 1, env.act_dim))
        states.append(env.previous_state)
    states = np.array(states)
    renderer = DMCEnv(opts.env, 0)
    renderer.render_states(states[:1], *CLIP_SIZE)  # the GL context's first frame, not counted
    render = encode = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(2 * opts.queries):
            start = rng.integers(0, len(states) - opts.segment)
            t = time.perf_counter()
            frames = renderer.render_states(states[start : start + opts.segment], *CLIP_SIZE)
            render += time.perf_counter() - t
            t = time.perf_counter()
            write_mp4(Path(tmp) / f"{i}.mp4", frames, FPS)
            encode += time.perf_counter() - t
    total = render + encode
    print(
        f"{opts.env}, {opts.queries} queries ({2 * opts.queries} clips of {opts.segment} frames, "
        f"{CLIP_SIZE[0]}x{CLIP_SIZE[1]}): render {render:.1f} s, encode {encode:.1f} s, total {total:.1f} s, "
        f"{total / opts.queries:.2f} s per query"
    )


if __name__ == "__main__":
    main()

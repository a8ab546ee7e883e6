import os
import subprocess
import sys

import numpy as np
import pytest

from common.env import DMCEnv
from conftest import ROOT


@pytest.mark.parametrize("name,obs_dim,act_dim", [("walker_walk", 24, 6), ("quadruped_walk", 78, 12)])
def test_dimensions_and_episode_length(name, obs_dim, act_dim):
    env = DMCEnv(name, seed=0)
    assert (env.obs_dim, env.act_dim, env.episode_length) == (obs_dim, act_dim, 1000)
    obs = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (obs_dim,)


def test_observation_is_flattened_in_dict_order():
    env = DMCEnv("walker_walk", seed=3)
    ts = env._env.reset()
    manual = np.concatenate(
        [np.asarray(ts.observation[k], np.float32).ravel() for k in ("orientations", "height", "velocity")]
    )
    assert np.array_equal(DMCEnv._flat(ts.observation), manual)


def test_actions_map_onto_the_actuator_range():
    env = DMCEnv("quadruped_walk", seed=0)
    env.reset()
    spec = env._env.action_spec()
    for a, want in ((-1.0, spec.minimum), (1.0, spec.maximum), (0.0, (spec.minimum + spec.maximum) / 2)):
        env.step(np.full(env.act_dim, a, np.float32))
        np.testing.assert_allclose(env._env.physics.data.ctrl, want, atol=1e-6)
    assert not np.allclose(spec.minimum, -1)  # quadruped's mapping is not the identity


def test_seeded_task_randomness_and_episode_end():
    a, b, c = DMCEnv("walker_walk", 1), DMCEnv("walker_walk", 1), DMCEnv("walker_walk", 2)
    oa, ob, oc = a.reset(), b.reset(), c.reset()
    assert np.array_equal(oa, ob) and not np.array_equal(oa, oc)
    dones = [a.step(np.zeros(6, np.float32))[2] for _ in range(1000)]
    assert dones[-1] and not any(dones[:-1])


RENDER = """
import os, sys
os.environ["MUJOCO_GL"] = "egl"
import numpy as np
from common.env import DMCEnv
env = DMCEnv("walker_walk", 0)
env.reset()
quality = env._env.physics.model.vis.quality
task = [quality.offsamples, quality.shadowsize]  # the task's own settings, before the first frame
frame = env.render()
np.save(sys.argv[1], np.concatenate([frame.ravel(), task, [quality.offsamples, quality.shadowsize]]).astype(np.int64))
"""


def test_frames_render_fast_unless_asked_for_the_tasks_own_settings_and_look_the_same(tmp_path):
    out = {}
    for name, full in (("fast", "0"), ("full", "1")):
        env = {**os.environ, "CLEANPEBBLE_RENDER_FULL": full}
        subprocess.run([sys.executable, "-c", RENDER, str(tmp_path / name)], cwd=ROOT, env=env, check=True)
        out[name] = np.load(tmp_path / f"{name}.npy")
    assert list(out["fast"][-2:]) == [0, 1024] and list(out["fast"][-4:-2]) == [4, 2048]  # walker's: 4 samples
    assert list(out["full"][-2:]) == list(out["full"][-4:-2])  # the task's settings kept
    fast, full = (v[:-4].reshape(240, 320, 3) for v in out.values())
    assert not np.array_equal(fast, full) and np.abs(fast - full).mean() < 1.0  # of 255: another image, alike

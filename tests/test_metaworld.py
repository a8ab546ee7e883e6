"""Meta-world beside our MuJoCo: installed as the README says, BPref's make_metaworld_env in what it means, every
named task validated by metaworld's own scripted experts, resumed bit for bit, run by every script with its success
logged, and bad input refused in one line before anything is written (docs/metaworld.md)."""

import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import ROOT, SMALL, argv, read_csv, until

if os.environ.get("CLEANPEBBLE_REQUIRE_METAWORLD") != "1":  # .ci/run sets it: there a missing install fails
    pytest.importorskip("metaworld", reason="Meta-world is not installed (requirements-metaworld.txt)")

from common.env import METAWORLD_INSTALL, MetaWorldEnv, evaluate, make_env  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from metaworld_experts import TASKS, expert, success_rate  # noqa: E402

NAMES = [f"metaworld_{t}-v3" for t in TASKS]
SCRIPTS = sorted(p.name for p in ROOT.glob("pebble_*.py")) + ["sac_true_reward.py", "pref_ppo.py"]


def test_the_install_is_the_readmes_one_command_and_cis_with_every_version_pinned():
    readme, ci = (ROOT / "README.md").read_text(), (ROOT / ".ci/run").read_text()
    assert METAWORLD_INSTALL == "pip install --no-deps -r requirements-metaworld.txt"
    assert f"pip install -r requirements.txt && {METAWORLD_INSTALL} && python" in readme
    assert "--no-deps -r requirements-metaworld.txt" in ci
    pins = [line for line in (ROOT / "requirements-metaworld.txt").read_text().splitlines() if line[:1].isalpha()]
    assert pins and all(re.fullmatch(r"[\w.-]+==[\w.]+", line) for line in pins), pins
    assert "metaworld==3.1.2" in pins


def test_env_is_bprefs_make_metaworld_env_500_steps_new_goal_each_reset_goal_hidden():
    env = make_env("metaworld_button-press-v3", 3)
    assert isinstance(env, MetaWorldEnv) and (env.obs_dim, env.act_dim, env.episode_length) == (39, 4, 500)
    goals = []
    for _ in range(3):
        obs = env.reset()
        assert obs.dtype == np.float32 and not obs[-3:].any()  # the goal is hidden, as in BPref's envs
        goals.append(env._env._target_pos.copy())
        dones = [env.step(np.zeros(4, np.float32))[2] for _ in range(500)]
        assert dones[-1] and not any(dones[:-1])
    assert not np.allclose(goals[0], goals[1]) and not np.allclose(goals[1], goals[2])  # _freeze_rand_vec False
    again, other = make_env("metaworld_button-press-v3", 3), make_env("metaworld_button-press-v3", 4)
    again.reset(), other.reset()
    assert np.array_equal(again._env._target_pos, goals[0]) and not np.allclose(other._env._target_pos, goals[0])
    shown = MetaWorldEnv("metaworld_button-press-v3", 3, goal_observable=True)
    assert np.allclose(shown.reset()[-3:], goals[0])  # the experts' view: the same goal, shown


def test_actions_are_clipped_to_minus_one_one():
    a, b = make_env("metaworld_drawer-open-v3", 1), make_env("metaworld_drawer-open-v3", 1)
    a.reset(), b.reset()
    for big in ([5.0, -7.0, 3.0, 9.0], [-2.0, 2.0, -2.0, -3.0]):
        oa, ra, _ = a.step(np.array(big, np.float32))
        ob, rb, _ = b.step(np.clip(big, -1, 1).astype(np.float32))
        assert np.array_equal(oa, ob) and ra == rb


def test_success_is_any_step_of_the_episode_and_evaluate_reports_the_rate():
    env, agent = make_env("metaworld_button-press-v3", 2), expert("button-press")
    obs, seen = env.reset(), []
    for _ in range(500):
        obs, _, _ = env.step(agent.act(obs))
        seen.append(env.episode_success)
    first = seen.index(1.0)  # the expert presses the button, and success stays 1 for the rest of the episode
    assert 0 < first < 499 and set(seen[first:]) == {1.0} and set(seen[:first]) == {0.0}
    env.reset()
    assert env.episode_success == 0.0
    idle = SimpleNamespace(act=lambda obs, deterministic=True: np.zeros(4, np.float32))
    assert evaluate(env, agent, 2)[3] == 1.0 and evaluate(env, idle, 2)[3] == 0.0
    assert evaluate(make_env("walker_walk", 0), SimpleNamespace(act=lambda o, deterministic: np.zeros(6)), 1)[3] is None


def test_the_learning_curves_reference_is_the_random_policys_success_in_percent(monkeypatch):
    import common.env

    outcomes = iter([1.0, 0.0, 1.0, 1.0])

    class Scripted(MetaWorldEnv):  # random actions on drawer-open, each episode's success dictated
        def step(self, action):
            obs, reward, done = super().step(action)
            if done:
                self.episode_success = next(outcomes)
            return obs, reward, done

    monkeypatch.setattr(common.env, "MetaWorldEnv", Scripted)
    assert common.env.random_policy_returns("metaworld_drawer-open-v3", [1, 2], 2) == [100.0, 0.0, 100.0, 100.0]


def test_the_fixed_pool_rollouts_take_a_meta_world_actor_at_its_depth(tmp_path):
    import torch

    import feedback_efficiency as fe
    import pebble_uniform as base

    env = make_env("metaworld_window-open-v3", 0)
    torch.save(base.Actor(env.obs_dim, env.act_dim, 8, 3).state_dict(), tmp_path / "actor_5.pt")
    data, provenance = fe.rollouts("metaworld_window-open-v3", [("actor_5", tmp_path / "actor_5.pt")], 1, 0, 8, 3)
    assert data["inputs"].shape == (1, 500, env.obs_dim + env.act_dim) and provenance["sources"] == ["actor_5"]


def test_success_stays_once_reached_even_if_the_task_undoes_it():
    env = make_env("metaworld_drawer-open-v3", 0)
    inner, flags = env._env.step, iter([0.0, 1.0, 0.0, 0.0, 1.0, 0.0])

    def step(action):
        obs, reward, terminated, truncated, info = inner(action)
        return obs, reward, terminated, truncated, dict(info, success=next(flags))

    env._env.step = step
    env.reset()
    seen = [env.step(np.zeros(4, np.float32)) and env.episode_success for _ in range(6)]
    assert seen == [0.0, 1.0, 1.0, 1.0, 1.0, 1.0]  # BPref: max over the episode's steps


@pytest.mark.parametrize("name", NAMES)
def test_a_restored_env_steps_on_bit_for_bit_across_resets(name):
    """A checkpoint's env: restored mid-episode into an env of another seed and history, it steps on as the original
    (observations, rewards, ends, success, the next episodes' goals)."""
    actions = np.random.default_rng(0).uniform(-1.2, 1.2, (1300, 4)).astype(np.float32)
    a = make_env(name, 5)
    a.reset()
    for t in range(620):
        if a.step(actions[t])[2]:
            a.reset()
    b = make_env(name, 99)
    b.reset()
    for t in range(37):
        b.step(actions[t])
    b.load_state_dict(a.state_dict())
    for t in range(620, 1300):
        (oa, ra, da), (ob, rb, db) = a.step(actions[t]), b.step(actions[t])
        assert np.array_equal(oa, ob) and (ra, da, a.episode_success) == (rb, db, b.episode_success), t
        if da:
            assert np.array_equal(a.reset(), b.reset())


RENDER = """
import sys
import mujoco
import numpy as np
from common.env import make_env
env, other = make_env(sys.argv[1], 1), make_env(sys.argv[1], 7)
env.reset(), other.reset()
for a in np.random.default_rng(0).uniform(-1, 1, (40, 4)):
    env.step(a)
now = env.render()
m, d = env._env.model, env._env.data
raw = mujoco.Renderer(m, 240, 320)
raw.update_scene(d, camera=env.CAMERA)
up = d.cam_xmat[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, env.CAMERA)].reshape(3, 3)[2, 1]
env.step(np.zeros(4))
frame = other.render_states(env.previous_state[None])[0]  # the state before that step, in another env's physics
np.save(sys.argv[2], np.stack([now, frame, raw.render()[::-1, ::-1]]))
np.save(sys.argv[2] + ".up.npy", np.array([up]))
"""


@pytest.mark.parametrize("name", ["metaworld_button-press-v3", "metaworld_door-open-v3"])
def test_clips_render_the_saved_states_as_the_run_saw_them(name, tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT)}
    subprocess.run([sys.executable, "-c", RENDER, name, str(tmp_path / "f.npy")], cwd=ROOT, env=env, check=True)
    now, frame, turned = np.load(tmp_path / "f.npy")
    assert now.shape == (240, 320, 3) and now.std() > 10  # a picture, not a blank
    assert np.array_equal(now, frame)  # the object and goal placements travel with the state
    # the camera's image "up" points down in the world (its XML mounts it upside down): the frame is turned 180 degrees
    assert np.load(tmp_path / "f.npy.up.npy")[0] < 0 and np.array_equal(now, turned)


def run(script: str, env_name: str, out: Path, *extra: str, python_prefix=()) -> subprocess.CompletedProcess:
    cmd = [sys.executable, *python_prefix, str(ROOT / script), "--env", env_name, "--output-dir", str(out), *extra]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_an_unknown_task_is_refused_in_one_line_listing_the_known_ones(tmp_path):
    proc = run("pebble_uniform.py", "metaworld_button-smash-v3", tmp_path)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert "unknown Meta-world task 'metaworld_button-smash-v3'" in lines[0]
    assert "metaworld_button-press-v3" in lines[0] and "metaworld_window-open-v3" in lines[0]
    assert not any(tmp_path.iterdir())


# a Python without metaworld: its import fails, as it does where requirements-metaworld.txt was not installed
BLOCKED = "import sys, runpy; sys.modules['metaworld'] = None; sys.argv = sys.argv[1:]; "
BLOCKED += "runpy.run_path(sys.argv[0], run_name='__main__')"


@pytest.mark.parametrize("script", ["pebble_uniform.py", "pref_ppo.py"])
def test_a_meta_world_task_without_metaworld_names_the_install_command(script, tmp_path):
    proc = run(script, "metaworld_button-press-v3", tmp_path, python_prefix=("-c", BLOCKED))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert "not installed" in lines[0] and METAWORLD_INSTALL in lines[0]
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_scripted_experts_succeed_under_our_mujoco(task):
    """metaworld's protocol: its scripted policy, 50 episodes, success if info["success"] at any step; its own
    test bar with its pinned mujoco is 90-100% per task (docs/metaworld.md)."""
    rate = success_rate(task, 50)
    assert rate >= 0.9, f"{task}: {rate:.2f}"


# tiny runs: one session at 1000, one evaluation at 1500 (pref_ppo: rollouts of 6 x 250, sessions at 3000, 4500)
TINY = {**SMALL, "--num-train-steps": "1500", "--eval-frequency": "1500", "--num-seed-steps": "500"}
TINY.update({"--num-unsup-steps": "500", "--max-feedback": "10", "--num-threads": "1"})
PPO_TINY = {"--n-envs": "6", "--n-steps": "250", "--num-unsup-steps": "3000", "--num-train-steps": "6000"}
PPO_TINY.update({"--max-feedback": "10", "--reward-batch": "5", "--num-interact": "1500", "--n-epochs": "1"})
PPO_TINY.update({"--unsup-epochs": "1", "--hidden-dim": "32", "--reward-update": "5", "--eval-frequency": "6000"})
PPO_TINY.update({"--num-eval-episodes": "1", "--num-threads": "1", "--batch-size": "100"})
OWN = {"pebble_qpa.py": {"--reward-epochs": "5"}, "pebble_surf.py": {"--reward-update-iters": "20"}}


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_every_script_runs_a_meta_world_task_and_logs_success(script, tmp_path):
    if script == "pref_ppo.py":
        flags = PPO_TINY
    elif script == "sac_true_reward.py":
        flags = {k: v for k, v in TINY.items() if k not in ("--num-interact", "--max-feedback", "--reward-batch")}
        flags = {k: v for k, v in flags.items() if k not in ("--reward-update", "--reset-update")}
    else:
        flags = {**TINY, **OWN.get(script, {})}
    proc = run(script, "metaworld_door-open-v3", tmp_path, *argv(flags))
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = tmp_path.glob("metaworld_door-open-v3/*/*/seed1")
    for table in ("train.csv", "eval.csv"):
        rows = read_csv(run_dir / table)
        assert rows and all(0.0 <= float(r["success"]) <= 1.0 for r in rows), table
    assert "success" in proc.stdout + proc.stderr  # the console's evaluation line gives the rate


@pytest.mark.slow
def test_a_person_labels_a_meta_world_run_on_the_page_in_a_real_browser(tmp_path):
    from test_human import FLAGS, HumanRun, browser, check_screenshot, query_shown

    driver = browser()
    flags = {**FLAGS, "--env": "metaworld_button-press-v3", "--num-seed-steps": "500", "--num-unsup-steps": "500"}
    flags.update(
        {"--num-train-steps": "2000", "--eval-frequency": "2000", "--max-feedback": "4", "--reward-batch": "2"}
    )
    run = HumanRun(tmp_path, base=argv(flags))  # sessions of 2 queries at steps 1000 and 1500
    try:
        driver.get(f"{run.url}/?token={run.token}")
        for session in (1, 2):
            for n in range(2):
                query = run.next_open(session)
                videos = until(
                    lambda n=n: query_shown(driver, f"query {n + 1} of 2", 0.2), 60, f"query {n + 1} playing"
                )
                assert all(v["width"] > 0 for v in videos), videos
                if session == 1 and n == 0:
                    driver.save_screenshot(str(tmp_path / "page.png"))
                    check_screenshot(tmp_path / "page.png", videos)  # the arm and the table, not a blank box
                assert run.post(query, "left") == 200
        assert run.wait() == 0, "".join(run.stderr)[-3000:]
    finally:
        driver.quit()
        run.proc.kill()
    (run_dir,) = tmp_path.glob("metaworld_button-press-v3/pebble_uniform/feedback4/seed7")
    assert len((run_dir / "labels.jsonl").read_text().splitlines()) == 4
    assert "success" in read_csv(run_dir / "eval.csv")[0]

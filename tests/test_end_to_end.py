"""The whole pipeline on the small flag set: files, columns, feedback schedule, determinism."""

import json

import pytest
import torch

import common
from conftest import SAC_FLAGS, SMALL_FLAGS, read_csv, run_script

BPREF_TRAIN_COLUMNS = {
    "actor_entropy",
    "actor_loss",
    "actor_target_entropy",
    "alpha_loss",
    "alpha_value",
    "batch_reward",
    "critic_entropy",
    "critic_entropy_max",
    "critic_entropy_min",
    "critic_loss",
    "critic_norm_entropy",
    "critic_norm_entropy_max",
    "critic_norm_entropy_min",
    "duration",
    "episode",
    "episode_reward",
    "labeled_feedback",
    "step",
    "total_feedback",
    "true_episode_reward",
}
TIMING = {"duration", "sps", "wall_time", "select_time", "train_time", "relabel_time"}


def test_files_columns_and_schedule(small_runs):
    run = small_runs[0]
    names = {p.name for p in run.iterdir()}
    assert {"config.json", "train.csv", "eval.csv", "sessions.csv", "DONE", "model_final.pt", "tb"} <= names
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    assert not any(p.name.startswith("checkpoint") for p in run.iterdir())  # deleted once DONE is written
    train, evals, sessions = (read_csv(run / f) for f in ("train.csv", "eval.csv", "sessions.csv"))
    assert BPREF_TRAIN_COLUMNS | {"sps"} <= set(train[0])
    assert {"step", "episode", "episode_reward", "total_feedback", "labeled_feedback", "wall_time"} <= set(evals[0])
    assert [int(r["step"]) for r in sessions] == [1500, 2000, 2500]
    assert [int(r["queries"]) for r in sessions] == [10, 10, 10]
    assert all(-1 <= float(r[c]) <= 1 for r in sessions for c in ("reward_pearson", "reward_spearman"))
    assert [int(r["total_feedback"]) for r in sessions] == [10, 20, 30]
    assert [int(r["step"]) for r in evals] == [1000, 2000, 3000]
    assert [int(r["step"]) for r in train] == [1000, 2000, 3000]
    # logged at each episode end, before the session of that step runs (BPref order: boundary, then session)
    assert [int(r["total_feedback"]) for r in train] == [0, 10, 30]
    assert train[0]["critic_entropy"] != "" and train[2]["critic_entropy"] == ""  # pre-training only
    assert all(float(r["sps"]) > 0 for r in train)
    done = json.loads((run / "DONE").read_text())
    assert done["total_feedback"] == 30 == sum(int(r["queries"]) for r in sessions)
    assert done["step"] == 3000 and done["final_eval_return"] == pytest.approx(float(evals[-1]["episode_reward"]))
    config = json.loads((run / "config.json").read_text())
    assert config["max_feedback"] == 30 and config["variant"] == "pebble_uniform" and config["seed"] == 7


def strip_timing(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_same_seed_and_flags_give_identical_logs_and_weights(small_runs):
    a, b = small_runs
    for name in ("train.csv", "eval.csv", "sessions.csv"):
        assert strip_timing(read_csv(a / name)) == strip_timing(read_csv(b / name)), name
    wa, wb = (torch.load(d / "model_final.pt") for d in small_runs)
    for part in ("actor", "critic", "reward_model"):
        assert all(torch.equal(wa[part][k], wb[part][k]) for k in wa[part]), part


def test_every_option_path_runs_on_quadruped(tmp_path):
    """Noisy teacher of every kind, diverse ensemble, corrected quirks and bf16 on the 78-dim quadruped (fp32 on a CPU
    that emulates bf16, where the run alone took 9 minutes: bf16's numerics are the unit tests' and bit_identity's)."""
    run_script(
        "pebble_uniform.py",
        "--env",
        "quadruped_walk",
        *SMALL_FLAGS,
        "--output-dir",
        str(tmp_path),
        "--ensemble",
        "diverse",
        "--no-bpref-quirks",
        "--precision",
        "bf16" if common.native_bf16() else "fp32",
        "--teacher-beta",
        "1",
        "--teacher-gamma",
        "0.9",
        "--teacher-eps-mistake",
        "0.1",
        "--teacher-eps-skip",
        "0.7",
        "--teacher-eps-equal",
        "0.2",
        "--tag",
        "noisy",
    )
    run = tmp_path / "quadruped_walk" / "pebble_uniform_noisy" / "feedback30" / "seed1"
    sessions = read_csv(run / "sessions.csv")
    queries, labeled = [int(r["queries"]) for r in sessions], [int(r["labeled"]) for r in sessions]
    assert queries == [10, 10, 10] and all(0 <= n <= q for n, q in zip(labeled, queries))
    assert [int(r["labeled_feedback"]) for r in sessions] == [sum(labeled[: i + 1]) for i in range(3)]
    assert all(float(r["thres_skip"]) > 0 and float(r["thres_equal"]) > 0 for r in sessions)
    done = json.loads((run / "DONE").read_text())
    assert done["total_feedback"] == 30 and done["labeled_feedback"] == sum(labeled)


def test_sac_true_reward_runs_on_the_same_schedule(tmp_path, small_runs):
    run_script("sac_true_reward.py", "--env", "walker_walk", "--seed", "7", *SAC_FLAGS, "--output-dir", str(tmp_path))
    run = tmp_path / "walker_walk" / "sac_true_reward" / "feedback0" / "seed7"
    assert {p.name for p in run.iterdir()} == {p.name for p in small_runs[0].iterdir()} - {"sessions.csv"}
    train, evals = read_csv(run / "train.csv"), read_csv(run / "eval.csv")
    assert list(train[0]) == list(read_csv(small_runs[0] / "train.csv")[0])
    assert [int(r["step"]) for r in evals] == [1000, 2000, 3000]
    assert all(r["episode_reward"] == r["true_episode_reward"] and r["total_feedback"] == "0" for r in train)

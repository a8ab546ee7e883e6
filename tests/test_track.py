"""--track: the same scalars as TensorBoard go to Weights & Biases (offline here: WANDB_MODE=offline)."""

import importlib.machinery
import os
import subprocess
import sys
import types

import pytest
import tyro

import pebble_uniform as pu
from conftest import ROOT, SMALL_FLAGS, read_csv

pytest.importorskip("wandb")
TIMING = {"duration", "sps", "wall_time", "select_time", "train_time", "relabel_time"}


def test_an_offline_tracked_run_writes_its_wandb_run_and_the_same_numbers(tmp_path, small_runs):
    argv = [sys.executable, "pebble_uniform.py", "--seed", "7", *SMALL_FLAGS, "--output-dir", str(tmp_path), "--track"]
    env = dict(os.environ, WANDB_MODE="offline", WANDB_SILENT="true")
    proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    run = tmp_path / "walker_walk" / "pebble_uniform" / "feedback30" / "seed7"
    run_id = (run / "wandb_id").read_text().strip()
    files = list((run / "wandb").glob(f"offline-run-*-{run_id}/run-{run_id}.wandb"))
    assert len(files) == 1, list((run / "wandb").iterdir())
    data = files[0].read_bytes()
    for key in ("train/actor_loss", "train/episode_reward", "eval/episode_reward", "sessions/reward_accuracy"):
        assert key.encode() in data, key
    for table in ("train.csv", "eval.csv", "sessions.csv"):  # tracking changes no number
        strip = [{k: v for k, v in r.items() if k not in TIMING} for r in read_csv(run / table)]
        assert strip == [{k: v for k, v in r.items() if k not in TIMING} for r in read_csv(small_runs[0] / table)]


def test_the_tracked_scalars_are_the_csv_rows_at_their_steps(tmp_path, monkeypatch):
    logged, inits = [], []

    class FakeRun:
        def log(self, scalars, step):
            logged.append((step, scalars))

        def finish(self):
            logged.append("finished")

    fake = types.ModuleType("wandb")  # an importable stand-in that records what the run logs
    fake.__spec__ = importlib.machinery.ModuleSpec("wandb", None)
    fake.init = lambda **k: inits.append(k) or FakeRun()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    flags = ["--seed", "2", *SMALL_FLAGS, "--output-dir", str(tmp_path), "--track", "--wandb-project-name", "proj"]
    pu.main(tyro.cli(pu.Args, args=[*flags, "--wandb-entity", "team", "--wandb-group", "grp"]))
    run = tmp_path / "walker_walk" / "pebble_uniform" / "feedback30" / "seed2"
    assert len(inits) == 1 and inits[0]["project"] == "proj" and inits[0]["entity"] == "team"
    assert inits[0]["group"] == "grp" and inits[0]["id"] == (run / "wandb_id").read_text().strip()
    assert inits[0]["config"]["seed"] == 2 and inits[0]["dir"] == str(run) and inits[0]["resume"] == "allow"
    assert logged[-1] == "finished"
    for table in ("train", "eval", "sessions"):
        rows = [(s, v) for s, v in logged[:-1] if any(k.startswith(f"{table}/") for k in v)]
        csv_rows = read_csv(run / f"{table}.csv")
        assert [s for s, _ in rows] == [int(r["step"]) for r in csv_rows]
        for (_, scalars), row in zip(rows, csv_rows):
            for key, value in scalars.items():
                assert float(row[key.split("/", 1)[1]]) == pytest.approx(value, rel=1e-12), key

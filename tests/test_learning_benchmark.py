"""benchmarks/learning.py: its plan of runs, resuming, and the table it writes (on hand-made run directories)."""

import json
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import learning  # noqa: E402


def parse(*argv):
    return learning.parse_args(list(argv))


def test_the_default_plan_is_the_grid_seed_by_seed_with_the_tasks_interleaved():
    runs = learning.planned(parse())
    walker, cheetah = learning.GRID["walker_walk"][0], learning.GRID["cheetah_run"][0]
    assert len(runs) == 10 * len(walker) + 5 * len(cheetah)
    seeds = [r.cell.seed for r in runs]
    assert seeds == sorted(seeds) and seeds.count(1) == len(walker) + len(cheetah) and seeds.count(6) == len(walker)
    first = [(r.cell.env, r.name) for r in runs if r.cell.seed == 1]
    assert first == [("walker_walk", a) for a in walker] + [("cheetah_run", a) for a in cheetah]
    for r in runs:
        command = r.command
        assert command[command.index("--preset") + 1] == "small" and "--num-threads" in command
        if r.cell.variant != "sac_true_reward":
            budget = 90 if r.name == "minmax_kmeans_half" else 180  # the small preset's budget names the dir
            assert command[command.index("--max-feedback") + 1] == str(budget)
            assert r.run_dir.parts[-2] == f"feedback{budget}"
    surf = next(r for r in runs if r.name == "surf")
    assert surf.command[surf.command.index("--reward-update-iters") + 1] == "100"
    assert surf.run_dir.parts[-3] == "pebble_surf_iters100"


def test_one_task_takes_its_grid_arms_or_the_ones_given():
    runs = learning.planned(parse("--env", "cheetah_run", "--seeds", "2"))
    assert [r.name for r in runs] == learning.GRID["cheetah_run"][0] and {r.cell.seed for r in runs} == {2}
    bf16 = learning.planned(parse("--env", "walker_walk", "--arms", "uniform_bf16", "--seeds", "1"))[0]
    assert bf16.command[bf16.command.index("--precision") + 1] == "bf16"
    assert bf16.run_dir.parts[-3] == "pebble_uniform_bf16"


def fake_run(run_dir, returns, pearson=None, wall=600.0):
    run_dir.mkdir(parents=True)
    rows = [
        "step,episode,episode_reward,episode_reward_std,true_episode_reward,total_feedback,labeled_feedback,wall_time"
    ] + [f"{10000 * (i + 1)},{i},{r},0,{r},0,0,0" for i, r in enumerate(returns)]
    (run_dir / "eval.csv").write_text("\n".join(rows) + "\n")
    if pearson is not None:
        (run_dir / "sessions.csv").write_text(
            f"step,reward_pearson,reward_spearman\n10000,0.1,0.1\n58000,{pearson},{pearson / 2}\n"
        )
    (run_dir / "DONE").write_text(json.dumps(dict(step=60000, wall_time=wall)))


def test_the_table_reads_mid_and_end_returns_and_the_last_session(tmp_path):
    opts = parse(
        "--output-dir", str(tmp_path), "--variants", "sac_true_reward", "uniform", "--seeds", "1", "2", "--env", "walker_walk"
    )
    runs = learning.planned(opts)
    values = {
        ("sac_true_reward", 1): [100, 200, 300, 400, 500, 600],
        ("sac_true_reward", 2): [0, 0, 100, 0, 0, 200],
        ("uniform", 1): [10, 20, 30, 40, 50, 60],
        ("uniform", 2): [1, 2, 3, 4, 5, 6],
    }
    for cell, name, _, run_dir, _ in runs:
        fake_run(
            run_dir, values[name, cell.seed], None if name.startswith("sac") else 0.4 + cell.seed / 10, wall=1200.0
        )
    text = learning.table(runs, [30000, 60000], [30.0, 34.0], 100.0, "python benchmarks/learning.py")
    first_table = text.split("\n\n")[0].splitlines()
    lines = {line.split(" | ")[0].strip("| "): line for line in first_table}
    assert "| 200 (200) | 300 / 100 | 400 (400) | 600 / 200 | no feedback |" in lines["sac_true_reward"]
    assert "| 16 (16) | 30 / 3 | 33 (33) | 60 / 6 | 0.50 / 0.25 ; 0.60 / 0.30 |" in lines["uniform"]
    assert "Random policy (uniform actions, 2 episodes on the evaluation envs): 32.0 +- 2.0." in text
    assert "| uniform | 2 | 20.0 | 50 |" in text  # wall minutes and steps/s from DONE
    assert "80 min of one-thread run time" in text


def test_a_finished_run_is_skipped_and_report_lists_the_missing_ones(tmp_path, capsys):
    argv = [
        "--output-dir",
        str(tmp_path / "runs"),
        "--variants",
        "uniform",
        "--seeds",
        "1",
        "2",
        "--env", "walker_walk",
        "--out",
        str(tmp_path / "out"),
    ]
    runs = learning.planned(parse(*argv))
    fake_run(runs[0][3], [50, 60, 70, 80, 90, 100], 0.5)
    assert learning.main([*argv, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "2 runs, 1 already finished, 1 to run" in out and "--seed 2" in out and "--seed 1 " not in out
    assert learning.main([*argv, "--report", "--random-episodes", "1"]) == 0
    text = (tmp_path / "out" / "walker_walk_summary.md").read_text()
    assert "Not finished, left out: uniform seed 2." in text and "| uniform | 1 |" in text
    assert (tmp_path / "out" / "walker_walk" / "walker_walk_curves.png").exists()


def test_bad_variants_and_workers_are_refused():
    for argv in (["--arms", "nope"], ["--workers", "0"]):
        with pytest.raises(SystemExit) as err:
            learning.main(argv)
        assert err.value.code == 2

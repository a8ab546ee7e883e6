"""benchmarks/learning.py: its plan of runs, resuming, and the table it writes (on hand-made run directories)."""

import json
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import learning  # noqa: E402


def parse(*argv):
    return learning.parse_args(list(argv))


def test_the_default_plan_is_four_scripts_and_bf16_uniform_on_three_seeds_seed_by_seed():
    runs = learning.planned(parse())
    assert len(runs) == 15
    assert [r[0].seed for r in runs] == [1] * 5 + [2] * 5 + [3] * 5
    names = [r[1] for r in runs[:5]]
    assert names == [
        "sac_true_reward",
        "pebble_uniform",
        "pebble_disagreement",
        "pebble_minmax_kmeans",
        "pebble_uniform_bf16",
    ]
    for cell, arm, command, run_dir, _ in runs:
        assert command[command.index("--preset") + 1] == "small" and "--num-threads" in command
        if cell.variant != "sac_true_reward":
            assert command[command.index("--max-feedback") + 1] == "180"  # the small preset's budget names the dir
            assert run_dir.parts[-2] == "feedback180"
    bf16 = runs[4][2]
    assert bf16[bf16.index("--precision") + 1] == "bf16" and runs[4][3].parts[-3] == "pebble_uniform_bf16"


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
        "--output-dir", str(tmp_path), "--variants", "sac_true_reward", "uniform", "--seeds", "1", "2", "--no-bf16"
    )
    runs = learning.planned(opts)
    values = {
        ("sac_true_reward", 1): [100, 200, 300, 400, 500, 600],
        ("sac_true_reward", 2): [0, 0, 100, 0, 0, 200],
        ("pebble_uniform", 1): [10, 20, 30, 40, 50, 60],
        ("pebble_uniform", 2): [1, 2, 3, 4, 5, 6],
    }
    for cell, name, _, run_dir, _ in runs:
        fake_run(
            run_dir, values[name, cell.seed], None if name.startswith("sac") else 0.4 + cell.seed / 10, wall=1200.0
        )
    text = learning.table(runs, [30000, 60000], [30.0, 34.0], 100.0, "python benchmarks/learning.py")
    first_table = text.split("\n\n")[0].splitlines()
    lines = {line.split(" | ")[0].strip("| "): line for line in first_table}
    assert "| 200 (200) | 300 / 100 | 400 (400) | 600 / 200 | no feedback |" in lines["sac_true_reward"]
    assert "| 16 (16) | 30 / 3 | 33 (33) | 60 / 6 | 0.50 / 0.25 ; 0.60 / 0.30 |" in lines["pebble_uniform"]
    assert "Random policy (uniform actions, 2 episodes on the evaluation envs): 32.0 +- 2.0." in text
    assert "| pebble_uniform | 2 | 20.0 | 50 |" in text  # wall minutes and steps/s from DONE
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
        "--no-bf16",
        "--out",
        str(tmp_path / "out"),
    ]
    runs = learning.planned(parse(*argv))
    fake_run(runs[0][3], [50, 60, 70, 80, 90, 100], 0.5)
    assert learning.main([*argv, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "2 runs, 1 already finished, 1 to run" in out and "--seed 2" in out and "--seed 1 " not in out
    assert learning.main([*argv, "--report", "--random-episodes", "1"]) == 0
    text = (tmp_path / "out" / "summary.md").read_text()
    assert "Not finished, left out: pebble_uniform seed 2." in text and "| pebble_uniform | 1 |" in text
    assert (tmp_path / "out" / "walker_walk_curves.png").exists()


def test_bad_variants_and_workers_are_refused():
    for argv in (["--variants", "nope"], ["--workers", "0"]):
        with pytest.raises(SystemExit) as err:
            learning.main(argv)
        assert err.value.code == 2

"""benchmarks/learning.py: its plan of runs, resuming, and the table it writes (on hand-made run directories)."""

import importlib
import json
import re
import shlex
import sys

import numpy as np
import scipy.stats

import pytest
import tyro

import common
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import learning  # noqa: E402


def parse(*argv):
    return learning.parse_args(list(argv))


def test_the_default_plan_is_the_grid_seed_by_seed_with_the_tasks_interleaved():
    runs = learning.planned(parse())
    quadruped = [r for r in runs if r.cell.env == "quadruped_walk"]
    runs = [r for r in runs if r.cell.env != "quadruped_walk"]
    walker, cheetah = learning.GRID["walker_walk"][0], learning.GRID["cheetah_run"][0]
    assert len(runs) == 10 * len(walker) + 5 * len(cheetah)
    seeds = [r.cell.seed for r in runs]
    assert seeds == sorted(seeds) and seeds.count(1) == len(walker) + len(cheetah) and seeds.count(6) == len(walker)
    first = [(r.cell.env, r.name) for r in runs if r.cell.seed == 1]
    assert first == [("walker_walk", a) for a in walker] + [("cheetah_run", a) for a in cheetah]
    # quadruped_walk at --preset cpu: the claims' arms on 10 seeds, disagreement and QPA on 5, SAC on 3
    per_arm = {
        name: sorted(r.cell.seed for r in quadruped if r.name == name) for name in learning.GRID["quadruped_walk"][0]
    }
    assert {name: len(s) for name, s in per_arm.items()} == dict(
        uniform=10, minmax_kmeans=10, minmax_kmeans_half=10, sac_true_reward=3, disagreement=5, qpa=5
    )
    assert per_arm["qpa"] == [1, 2, 3, 4, 5] and per_arm["sac_true_reward"] == [1, 2, 3]
    for r in quadruped:
        assert r.command[r.command.index("--preset") + 1] == "cpu"
        if r.cell.variant != "sac_true_reward":  # the paper protocol: 1000 labels, 500 for claim (b)
            assert r.command[r.command.index("--max-feedback") + 1] == (
                "500" if r.name == "minmax_kmeans_half" else "1000"
            )
    assert len(learning.planned(parse("--env", "quadruped_walk", "--seeds", "1", "2"))) == 2 * 6  # --seeds: every arm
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
    king = learning.planned(parse("--env", "walker_walk", "--arms", "uniform_king", "--seeds", "1"))[0]
    assert king.command[king.command.index("--feedback-mode") + 1] == "king"
    assert king.run_dir.parts[-3] == "pebble_uniform_king"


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
    (run_dir / "config.json").write_text(json.dumps(dict(cpu="Fake CPU (AVX2)")))


def planned_run(argv, command):
    """The planned run that `command` runs."""
    return next(r for r in learning.planned(parse(*argv)) if r.command == command)


def first_rows(summary: str) -> dict:
    """Each arm's first table row in a summary (its statistics table's), split into cells."""
    rows = {}
    for line in summary.splitlines():
        if line.startswith("| "):
            rows.setdefault(line.split(" | ")[0].strip("| "), line.split(" | "))
    return rows


FINALS = {  # arm: final return of seeds 1-4
    "sac_true_reward": [800, 900, 700, 850],
    "uniform": [200, 300, 250, 100],
    "minmax_kmeans": [260, 290, 300, 400],
    "minmax_kmeans_half": [100, 310, 200, 90],
    "uniform_king": [150, 320, 200, 90],
}


def test_the_summary_is_rliables_statistics_and_the_claims_paired_by_seed(tmp_path):
    opts = parse(
        "--output-dir", str(tmp_path), "--env", "walker_walk", "--arms", *FINALS, "--seeds", "1", "2", "3", "4"
    )
    runs = learning.planned(opts)
    accuracy = {}
    for r in runs:
        final = FINALS[r.name][r.cell.seed - 1]
        fake_run(r.run_dir, [0, 100, 100, 100, 100, final], None if r.name.startswith("sac") else 0.3, wall=1800.0)
        if not r.name.startswith("sac"):
            accuracy[r.run_dir] = dict(accuracy=0.7 + final / 10000, spearman=0.5)
            accuracy[r.run_dir].update({"pool": "a1b2"} if r.cell.seed < 3 else {})  # seeds 3, 4 kept with none
    table = learning.scores(runs, 60000, accuracy)
    u, m = table["uniform"], table["minmax_kmeans"]
    assert u.final.tolist() == [200, 300, 250, 100] and u.seeds == [1, 2, 3, 4]
    assert np.allclose(u.auc, [(50 + 300 + (100 + f) / 2) / 5 for f in FINALS["uniform"]])  # trapezoids: 10k / 50k
    assert np.isnan(table["sac_true_reward"].accuracy).all() and np.allclose(m.accuracy, 0.7 + m.final / 10000)
    text = learning.summary("walker_walk", table, [30.0, 34.0], runs, [], 60000, "python benchmarks/learning.py")
    rows = first_rows(text)
    iqm = scipy.stats.trim_mean(FINALS["uniform"], 0.25)
    assert rows["uniform"][2].startswith(f"{iqm:.0f} [") and rows["uniform"][3].startswith("212 [")
    poi = np.mean([(a > b) + 0.5 * (a == b) for a in FINALS["minmax_kmeans"] for b in FINALS["uniform"]])
    assert rows["minmax_kmeans"][5].startswith(f"{poi:.2f} [")
    d = np.subtract(FINALS["minmax_kmeans"], FINALS["uniform"])  # paired by seed: +60, -10, +50, +300
    claim_a = next(line for line in text.splitlines() if line.startswith("| (a)"))
    assert f"| {d.mean():+.0f} [" in claim_a and "3/4 seeds higher" in claim_a
    claim_b = next(line for line in text.splitlines() if line.startswith("| (b)"))
    assert "1/4 seeds higher" in claim_b and f"{np.mean(d) / 10000:+.3f} [" in claim_a
    claim_c = next(line for line in text.splitlines() if line.startswith("| (c)"))  # the proposal: -50, +20, -50, -10
    assert "| -22 [" in claim_c and "1/4 seeds higher" in claim_c
    rivals = text.split("The other arms against uniform")[1].split("\n\n")[1].splitlines()  # the arms of no claim
    assert [line.split(" | ")[0] for line in rivals] == ["| arm", "|---|---|---|---|", "| sac_true_reward"]
    assert "| +600 [" in rivals[2] and "4/4 seeds higher" in rivals[2] and rivals[2].endswith("| n/a |")  # +600, +600,
    # +450, +750; no reward model, so no held-out accuracy
    assert "Spearman 1.00" in text  # held-out accuracy here rises with the final return, run by run
    n = len(accuracy) // 2
    # held-out scores compare only on one pool: the statistics table and the correlation keep the recorded one's runs
    assert rows["uniform"][7].startswith("0.725 [") and rows["uniform"][7].endswith("(2 of 4 seeds)")  # 0.72, 0.73
    assert rows["sac_true_reward"][7] == "n/a" and f"over the {n} PEBBLE runs scored on the pool a1b2:" in text
    assert f"from the pool a1b2 ({n} runs), unrecorded ({n} runs): the pools differ, so held-out scores" in text
    assert "| uniform | 2 | 30.0 | 33 |" in text and "10.0 core-hours" in text and "20 finished runs" in text


def test_a_noisy_teacher_arm_is_set_against_uniform_under_the_same_teacher(tmp_path):
    finals = {"uniform": [900, 900, 900], "uniform_mistake0.3": [100, 200, 300],
              "disagreement_mistake0.3": [150, 150, 400], "rime_mistake0.3": [200, 100, 500]}  # fmt: skip
    opts = parse("--output-dir", str(tmp_path), "--env", "walker_walk", "--arms", *finals, "--seeds", "1", "2", "3")
    runs = learning.planned(opts)
    for r in runs:
        fake_run(r.run_dir, [0, 100, 100, 100, 100, finals[r.name][r.cell.seed - 1]], 0.3)
    table = learning.scores(runs, 60000, {})
    text = learning.summary("walker_walk", table, [30.0], runs, [], 60000, "python")
    rows = first_rows(text)
    poi = np.mean([(a > b) + 0.5 * (a == b) for a in finals["disagreement_mistake0.3"] for b in [100, 200, 300]])
    assert rows["uniform_mistake0.3"][5] == "-" and rows["disagreement_mistake0.3"][5].startswith(f"{poi:.2f} [")
    assert "set against uniform under the same teacher (uniform_mistake{eps})" in text
    others = text.split("The other arms against uniform under the same teacher")[1].split("\n\n")[1].splitlines()
    assert others[2].startswith("| disagreement_mistake0.3 | +33 [") and len(others) == 3  # +50, -50, +100
    claim_e = next(line for line in text.splitlines() if line.startswith("| (e)"))
    assert claim_e.startswith("| (e) RIME beats uniform under the mistake teacher at eps 0.3 | +67 [")  # +100 -100 +200
    assert "| (f) RIME beats disagreement under the mistake teacher at eps 0.3 | +33 [" in text
    del table["rime_mistake0.3"]  # the arms of no claim left: the claims' sentence says so, with no empty table
    text = learning.summary("walker_walk", table, [30.0], runs, [], 60000, "python")
    assert "seeds where higher): none here.\n\nThe other arms" in text and "| claim |" not in text


def test_rimes_ablation_arms_run_apart_from_rime_and_are_claims_against_it(tmp_path):
    finals = {"uniform_mistake0.1": [100, 200, 300], "rime_mistake0.1": [400, 300, 500],
              "rime_mistake0.1_nofilter": [350, 350, 400], "rime_mistake0.1_nowarm": [100, 250, 200]}  # fmt: skip
    opts = parse("--output-dir", str(tmp_path), "--env", "walker_walk", "--arms", *finals, "--seeds", "1", "2", "3")
    runs = learning.planned(opts)
    rime = {r.name: r for r in runs if r.cell.seed == 1}
    assert len({r.run_dir for r in rime.values()}) == 4  # no ablation run is taken for RIME's own, finished one
    for name, flags in (("rime_mistake0.1_nofilter", ["--no-trust", "--no-flipping"]), ("rime_mistake0.1_nowarm",
                        ["--warm-start-steps", "0"])):  # fmt: skip
        command = rime[name].command
        assert command[command.index("--teacher-eps-mistake") + 1] == "0.1" and set(flags) <= set(command)
        assert not set(flags) & set(rime["rime_mistake0.1"].command)
    for r in runs:
        fake_run(r.run_dir, [0, 100, 100, 100, 100, finals[r.name][r.cell.seed - 1]], 0.3)
    text = learning.summary("walker_walk", learning.scores(runs, 60000, {}), [30.0], runs, [], 60000, "python")
    assert "| (i) RIME beats itself without its label filter, at eps 0.1 | +33 [" in text  # +50 -50 +100
    assert "| (j) RIME beats itself without its warm start, at eps 0.1 | +217 [" in text  # +300 +50 +300
    others = text.split("The other arms against uniform under the same teacher")[1].split("\n\n")[1].splitlines()
    assert [line.split(" | ")[0] for line in others[2:]] == ["| rime_mistake0.1_nofilter", "| rime_mistake0.1_nowarm"]


@pytest.mark.parametrize("name", sorted(learning.ARMS))
def test_every_named_arms_command_is_one_its_script_takes_with_the_arms_flags_set(name):
    """A flag the variant's Args lacks, or a value it cannot hold, would fail only when the grid starts the run."""
    run = learning.planned(parse("--env", "walker_walk", "--arms", name, "--seeds", "1"))[0]
    args = common.config.resolve(tyro.cli(importlib.import_module(run.command[1][:-3]).Args, args=run.command[2:]))
    extra = list(learning.ARMS[name].extra)
    while extra:
        flag = extra.pop(0)[2:]
        if flag.startswith("no-") and not hasattr(args, flag.replace("-", "_")):
            assert getattr(args, flag[3:].replace("-", "_")) is False, flag
        else:
            assert str(getattr(args, flag.replace("-", "_"))) == extra.pop(0), flag


def test_a_meta_world_run_is_scored_by_its_success_rate(tmp_path):
    fake_run(tmp_path / "run", [500.0, 900.0, 950.0])
    eval_csv = tmp_path / "run" / "eval.csv"
    rows = eval_csv.read_text().splitlines()
    eval_csv.write_text("\n".join([rows[0] + ",success"] + [r + f",{v}" for r, v in zip(rows[1:], (0.0, 0.5, 0.9))]))
    steps, scores = learning.evaluations(tmp_path / "run")
    assert steps.tolist() == [10000, 20000, 30000] and np.allclose(scores, [0, 50, 90])  # in %, not the returns
    assert learning.eval_at(tmp_path / "run", 30000) == 90.0
    assert np.isclose(learning.auc(tmp_path / "run"), (25 + 70) / 2)


def test_the_claims_pair_a_seeds_held_out_scores_only_on_one_pool():
    def arm(final: list, accuracy: list, pools: list) -> learning.Scores:
        n = len(final)
        ones = np.full(n, 0.5)
        return learning.Scores(
            list(range(1, n + 1)), np.array(final), np.array(final), np.array(accuracy), ones, ones, pools
        )

    uniform = arm([100.0, 100.0, 100.0], [0.70, 0.80, 0.75], ["unrecorded"] * 3)
    minmax = arm([110.0, 90.0, 120.0], [0.72, 0.85, 0.60], ["unrecorded", "unrecorded", "f00d"])  # seed 3: a new pool
    held_out = learning.paired(minmax, uniform, "accuracy", 3)
    assert held_out.startswith("+0.035 [") and held_out.endswith("2/2 seeds higher; 1 seed on two pools left out")
    assert learning.paired(minmax, uniform, "final", 0).endswith("2/3 seeds higher")  # a return pairs on every seed
    apart = learning.paired(arm([1.0], [0.6], ["f00d"]), arm([2.0], [0.7], ["unrecorded"]), "accuracy", 3)
    assert apart == "n/a (1 seed on two pools left out)"
    unscored = arm([2.0], [np.nan], ["unrecorded"])  # SAC on the true reward, or a run waiting for its pool (None)
    assert learning.paired(unscored, arm([1.0], [0.6], [None]), "accuracy", 3) == "n/a"  # no reward: no pools apart
    assert learning.main_pool(["unrecorded"] * 3 + ["f00d"] * 2 + ["beef"]) == "f00d"  # recorded, then most runs
    assert learning.main_pool(["unrecorded"] * 2) == "unrecorded" and learning.main_pool([]) is None


def test_a_finished_run_is_skipped_and_report_lists_the_missing_ones(tmp_path, capsys):
    argv = [
        "--output-dir",
        str(tmp_path / "runs"),
        "--variants",
        "uniform",
        "--seeds",
        "1",
        "2",
        "--env",
        "walker_walk",
        "--out",
        str(tmp_path / "out"),
        "--data",
        str(tmp_path / "data"),
        "--archive",
        str(tmp_path / "kept"),
    ]
    runs = learning.planned(parse(*argv))
    fake_run(runs[0][3], [50, 60, 70, 80, 90, 100], 0.5)
    assert learning.main([*argv, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "2 runs, 1 already finished, 1 to run" in out and "--seed 2" in out and "--seed 1 " not in out
    assert learning.main([*argv, "--report", "--random-episodes", "1"]) == 0
    text = (tmp_path / "out" / "walker_walk" / "summary.md").read_text()
    assert "Not finished, left out: uniform seed 2." in text and "| uniform | 1 |" in text
    for figure in ("walker_walk_curves.png", "profiles.png", "profiles.pdf"):
        assert (tmp_path / "out" / "walker_walk" / figure).exists()
    assert not (tmp_path / "data").exists()  # no run has a reward model to score: no pool made


def test_bad_variants_and_workers_are_refused():
    for argv in (["--arms", "nope"], ["--workers", "0"]):
        with pytest.raises(SystemExit) as err:
            learning.main(argv)
        assert err.value.code == 2


def test_heldout_scores_the_runs_own_final_reward_model(small_runs):
    import feedback_efficiency as fe
    import torch

    run_dir = small_runs[0]
    run = learning.Planned(learning.sweep.Cell("walker_walk", "uniform", 30, 7), "uniform", [], run_dir, None)
    obs_dim, act_dim = 24, 6
    model = learning.reward_model(run_dir, "pebble_uniform.py", obs_dim + act_dim)
    inputs = np.random.default_rng(0).normal(size=(12, 60, obs_dim + act_dim)).astype(np.float32)
    r_hat = model.predict(torch.as_tensor(inputs)).numpy()
    for sign in (1, -1):  # a pool whose true reward is the run's r_hat (then its negative)
        data = dict(inputs=inputs, rewards=sign * r_hat, obs_dim=obs_dim, act_dim=act_dim)
        accuracy = learning.heldout(run, fe.test_pairs(data, 10, 300), obs_dim + act_dim)["accuracy"]
        assert accuracy > 0.99 if sign == 1 else accuracy < 0.01
    module, args = learning.script_args(run_dir, "pebble_uniform.py")
    torch.manual_seed(1)
    fresh = module.RewardEnsemble(
        obs_dim + act_dim, args, torch.device("cpu")
    )  # the run's architecture, not its weights
    data = dict(inputs=inputs, rewards=r_hat, obs_dim=obs_dim, act_dim=act_dim)
    assert fe.metrics(fresh, fe.test_pairs(data, 10, 300))["accuracy"] < 0.9
    sac = run._replace(cell=run.cell._replace(variant="sac_true_reward"))
    assert learning.heldout(sac, None, obs_dim + act_dim) == {}


def kept_argv(tmp_path, arms: list, seeds: list) -> list:
    """walker_walk's arms and seeds, with the runs, the archive and the report in tmp_path."""
    argv = ["--env", "walker_walk", "--arms", *arms, "--seeds", *map(str, seeds), "--random-episodes", "1"]
    return argv + [
        "--output-dir",
        str(tmp_path / "runs"),
        "--archive",
        str(tmp_path / "kept"),
        "--out",
        str(tmp_path / "out"),
    ]


def test_a_finished_run_is_kept_in_the_archive_and_reported_from_it_alone(tmp_path, small_runs, monkeypatch, capsys):
    import shutil

    import feedback_efficiency as fe

    argv = kept_argv(tmp_path, ["uniform", "sac_true_reward"], [7])
    uniform, sac = learning.planned(parse(*argv))
    shutil.copytree(small_runs[0], uniform.run_dir)  # a real run: its reward model gets scored
    fake_run(sac.run_dir, [0, 100, 200, 300, 400, 500])
    inputs = np.random.default_rng(0).normal(size=(12, 60, 30)).astype(np.float32)
    data = dict(inputs=inputs, rewards=inputs[..., 0], obs_dim=24, act_dim=6)
    monkeypatch.setattr(learning, "heldout_set", lambda *_: (fe.test_pairs(data, 10, 300), 30, "f1e2d3c4b5a69788"))
    assert learning.main([*argv, "--report"]) == 0
    text = (tmp_path / "out" / "walker_walk" / "summary.md").read_text()
    expected = learning.heldout(uniform, fe.test_pairs(data, 10, 300), 30)
    kept = json.loads((uniform.kept / learning.HELDOUT).read_text())
    assert kept == dict({k: float(v) for k, v in expected.items()}, pool="f1e2d3c4b5a69788")  # and its pool
    assert "Held-out pairs from the pool f1e2d3c4b5a69788 (1 run)." in text
    assert f"{kept['accuracy']:.3f} [" in text and json.loads((sac.kept / learning.HELDOUT).read_text()) == {}
    assert f"| {common.cpu_kind()} |" in text and "| Fake CPU (AVX2) |" in text  # each run's CPU kind
    assert sorted(p.name for p in uniform.kept.iterdir()) == sorted([*learning.KEPT, learning.HELDOUT])

    shutil.rmtree(tmp_path / "runs")  # a fresh clone: only the archive is left, and it is enough
    monkeypatch.setattr(learning, "heldout_set", None)  # the kept scores are read, not computed again
    assert learning.main([*argv, "--report"]) == 0
    assert (tmp_path / "out" / "walker_walk" / "summary.md").read_text() == text
    capsys.readouterr()
    assert (
        learning.main([*argv, "--dry-run"]) == 0 and "2 runs, 2 already finished, 0 to run" in capsys.readouterr().out
    )
    (sac.kept / "DONE").unlink()  # a copy cut short before its DONE is not a finished run
    assert [r.name for r in learning.planned(parse(*argv)) if learning.finished(r) is None] == ["sac_true_reward"]


def test_a_run_finished_before_its_tasks_walking_pool_is_scored_on_it_once_it_is_made(
    tmp_path, small_runs, monkeypatch, capsys
):
    import shutil

    import torch

    import feedback_efficiency as fe
    import walking_pool

    monkeypatch.setattr(learning, "WALKING_TASKS", ("walker_walk",))
    monkeypatch.setattr(walking_pool, "WALKING", tmp_path / "walking")
    argv = kept_argv(tmp_path, ["uniform"], [7])
    (uniform,) = learning.planned(parse(*argv))
    shutil.copytree(small_runs[0], uniform.run_dir)
    monkeypatch.setattr(learning, "heldout_set", None)  # no pool yet: nothing is scored
    assert learning.main([*argv, "--report"]) == 0
    assert json.loads((uniform.kept / learning.HELDOUT).read_text()) == dict(pool=None)
    kept, ran = (torch.load(d / learning.MODEL) for d in (uniform.kept, uniform.run_dir))
    assert list(kept) == ["reward_model"] and all(
        v.equal(ran["reward_model"][k]) for k, v in kept["reward_model"].items()
    )
    assert (
        "1 run not scored yet: the task's walking pool is not made"
        in (tmp_path / "out/walker_walk/summary.md").read_text()
    )

    inputs = np.random.default_rng(1).normal(size=(12, 60, 30)).astype(np.float32)
    data = dict(inputs=inputs, rewards=inputs[..., 0], obs_dim=24, act_dim=6)
    fe.write_pool(tmp_path / "walking" / "walker_walk", data, dict(made_from="a test"))
    monkeypatch.setattr(learning, "heldout_set", lambda *_: (fe.test_pairs(data, 10, 300), 30, fe.fingerprint(data)))
    expected = learning.heldout(uniform, fe.test_pairs(data, 10, 300), 30)  # the run's model, on the walking pool
    shutil.rmtree(tmp_path / "runs")  # a fresh clone: the archive's kept model is scored
    assert learning.main([*argv, "--report"]) == 0
    kept = json.loads((uniform.kept / learning.HELDOUT).read_text())
    assert kept == dict({k: float(v) for k, v in expected.items()}, pool=fe.fingerprint(data))
    assert not (uniform.kept / learning.MODEL).exists()  # scored: the megabytes go
    assert "not scored yet" not in (tmp_path / "out/walker_walk/summary.md").read_text()
    monkeypatch.setattr(learning, "heldout_set", None)  # scored on the walking pool: read, not computed again
    assert learning.main([*argv, "--report"]) == 0
    capsys.readouterr()


def test_a_walking_pool_is_made_once_from_an_archived_sac_runs_actors(tmp_path, capsys):
    import torch

    import feedback_efficiency as fe
    import pebble_uniform as base
    import walking_pool

    run = walking_pool.sac_run(tmp_path / "kept", "walker_walk", 3)
    (run / "snapshots").mkdir(parents=True)
    for step in (10, 20):
        torch.manual_seed(step)
        torch.save(base.Actor(24, 6, 8, 1).state_dict(), run / "snapshots" / f"actor_{step}.pt")
    (run / "config.json").write_text(json.dumps(dict(hidden_dim=8, hidden_depth=1)))
    argv = ["--env", "walker_walk", "--seed", "3", "--episodes", "1", "--archive", str(tmp_path / "kept")]
    with pytest.raises(SystemExit, match="no finished sac_true_reward run of seed 3"):
        walking_pool.main([*argv, "--out", str(tmp_path / "pools")])
    (run / "DONE").write_text("{}")
    walking_pool.main([*argv, "--out", str(tmp_path / "pools")])
    made = tmp_path / "pools" / "walker_walk"
    data, provenance = fe.read_pool(made), json.loads((made / "provenance.json").read_text())
    assert data["inputs"].shape == (3, 1000, 30) and provenance["sources"] == ["random", "actor_10", "actor_20"]
    assert provenance["snapshot_steps"] == [10, 20] and provenance["fingerprint"] == fe.fingerprint(data)
    assert provenance["episode_returns"] == pytest.approx(data["rewards"].sum(1).tolist())
    random_actions = data["inputs"][0, :, 24:]
    assert np.abs(random_actions).max() <= 1 and not np.allclose(random_actions, data["inputs"][1, :, 24:])
    actor = base.Actor(24, 6, 8, 1)
    actor.load_state_dict(torch.load(run / "snapshots" / "actor_20.pt"))
    with torch.no_grad():  # the actors act as the scripts evaluate them: tanh(mu), not a sample
        mu = actor(torch.as_tensor(data["inputs"][2, :, :24]))[0]
    assert np.allclose(torch.tanh(mu).numpy(), data["inputs"][2, :, 24:], atol=1e-6) and provenance["deterministic"]
    with pytest.raises(SystemExit, match="exists: a task's walking pool is made once"):
        walking_pool.main([*argv, "--out", str(tmp_path / "pools")])
    walking_pool.main([*argv, "--out", str(tmp_path / "again")])  # the same actors, the same pool
    assert fe.fingerprint(fe.read_pool(tmp_path / "again" / "walker_walk")) == provenance["fingerprint"]
    for p in (run / "snapshots").iterdir():
        p.unlink()
    with pytest.raises(SystemExit, match="saved no actors"):
        walking_pool.main([*argv, "--out", str(tmp_path / "none")])
    capsys.readouterr()


def test_the_grid_archives_each_run_as_it_finishes(tmp_path, monkeypatch):
    assert "--snapshot-every" not in learning.planned(parse(*kept_argv(tmp_path, ["sac_true_reward"], [1])))[0].command
    monkeypatch.setattr(learning, "WALKING_TASKS", ("walker_walk",))  # its SAC runs' actors: the walking pool's
    argv = kept_argv(tmp_path, ["sac_true_reward"], [1, 2])
    ran = []

    def run_one(command, log):  # a run: writes its directory and its saved actors, then fails for seed 2
        run = planned_run(argv, command)
        ran.append(run.cell.seed)
        fake_run(run.run_dir, [0, 100, 200, 300, 400, 500])
        assert command[command.index("--snapshot-every") + 1] == str(learning.SNAPSHOT_EVERY)
        (run.run_dir / "snapshots").mkdir()
        (run.run_dir / "snapshots" / "actor_50000.pt").write_bytes(b"an actor")
        return 0 if run.cell.seed == 1 else 1

    monkeypatch.setattr(learning, "run_one", run_one)
    assert learning.main(argv) == 1
    first, second = learning.planned(parse(*argv))
    assert sorted(ran) == [1, 2] and (first.kept / "DONE").exists() and not second.kept.exists()  # 2 workers: any order
    kept = sorted(p.name for p in first.kept.iterdir())  # SAC on the true reward: no sessions, no reward model
    assert kept == sorted(["DONE", "config.json", "eval.csv", learning.HELDOUT, "snapshots"])
    assert (first.kept / "eval.csv").read_bytes() == (first.run_dir / "eval.csv").read_bytes()
    assert (first.kept / "snapshots" / "actor_50000.pt").read_bytes() == b"an actor"  # a walking pool's policies


def test_the_default_archive_is_a_folder_git_keeps():
    import subprocess

    where = parse().archive / "walker_walk" / "pebble_uniform" / "feedback180" / "seed1" / "eval.csv"
    check = subprocess.run(["git", "check-ignore", "-q", str(where)], cwd=ROOT, capture_output=True)
    if check.returncode == 128:
        pytest.skip("not a git checkout")
    assert check.returncode == 1, f"{where} is git-ignored: a run kept there would be lost with the machine"


def test_hours_starts_only_the_runs_that_end_within_the_sitting(tmp_path, monkeypatch, capsys):
    argv = kept_argv(tmp_path, ["uniform"], [1, 2, 3, 4]) + ["--workers", "1", "--hours", "1"]
    first, *_ = learning.planned(parse(*argv))
    fake_run(first.kept, [0, 100, 200, 300, 400, 500], 0.3, wall=1500.0)  # kept from an earlier sitting: 25 min
    clock, ran = [1e6], []

    def run_one(command, log):  # a run of 25 minutes on the clock
        run = planned_run(argv, command)
        ran.append(run.cell.seed)
        clock[0] += 1500.0
        fake_run(run.run_dir, [0, 100, 200, 300, 400, 500], 0.3, wall=1500.0)
        return 0

    monkeypatch.setattr(learning, "run_one", run_one)
    monkeypatch.setattr(learning.time, "time", lambda: clock[0])
    assert learning.main(argv) == 0
    assert ran == [2, 3]  # 25 + 25 minutes fit the hour; a third would end at 75
    out = capsys.readouterr().out
    assert "1 runs not started: they would end after --hours 1.0" in out
    assert "Not finished, left out: uniform seed 4." in (tmp_path / "out" / "walker_walk" / "summary.md").read_text()
    with pytest.raises(SystemExit):
        learning.main([*argv, "--hours", "0"])
    # a sitting that names one seed alone knows the arm's other finished seeds: 12 minutes left, 25 expected
    ran.clear()
    assert learning.main(kept_argv(tmp_path, ["uniform"], [4]) + ["--workers", "1", "--hours", "0.2"]) == 1
    assert ran == [] and "1 runs not started" in capsys.readouterr().out  # and none finished to report: exit 1
    # another task with nothing finished is expected to take what the finished runs took (25 min), not 0
    cheetah = learning.planned(parse("--env", "cheetah_run", "--arms", "uniform", "--seeds", "1"))[0]
    assert learning.expected_minutes([learning.finished(first)])(cheetah) == 25.0
    assert learning.expected_minutes([])(cheetah) == 0.0


# the grid's and the other reports' (docs/rivals.md's, docs/king-of-the-hill.md's); three-seeds/ is the first grid's
# snapshot, written by an earlier report in another layout (docs/learning.md says so)
REPORTS = sorted(p for p in (ROOT / "docs").glob("**/learning/*/summary.md") if p.parent.name != "three-seeds")


@pytest.mark.slow
@pytest.mark.parametrize("path", REPORTS, ids=lambda p: str(p.relative_to(ROOT / "docs").parent))
def test_the_committed_summary_is_the_report_of_the_archived_runs_it_lists(path, tmp_path):
    """Every committed summary.md (the grid's docs/learning/{env}/ and the other reports' folders) is what its own
    command, the one it names, writes with --report from the committed archive alone (an empty runs folder): every
    table, statistic and wall time, from the runs its cost table lists, so a number edited by hand, a stale summary
    or a change to the statistics fails here. The random policy's line is left out: it comes from episodes of the
    env, not from the archive. Runs archived after the summary was written are not in its list."""
    committed = path.read_text()
    costs = committed.split("| run | seed | wall time (min) |")[1]
    listed = set(re.findall(r"^\| ([\w.]+) \| (\d+) \| ", costs, re.M))
    invocation = committed.split("Command:\n\n    ")[1].strip()
    assert invocation.startswith("python benchmarks/learning.py ") and "--report" in invocation
    opts = parse(*shlex.split(invocation)[2:], "--output-dir", str(tmp_path))
    env = path.parent.name  # the command's one task, or one of the default grid's
    assert opts.env in (None, env)
    planned = [r for r in learning.planned(opts) if r.cell.env == env]
    ran = [r for r in map(learning.finished, planned) if r and (r.name, str(r.cell.seed)) in listed]
    assert len(ran) == len(listed) >= 5
    missing = re.search(r"^Not finished, left out: (.*)\.$", committed, re.M)
    end = learning.resolved(env, learning.preset_of(opts, env)).num_train_steps
    table = learning.scores(ran, end, {r.run_dir: learning.reward_scores(r, opts) for r in ran})
    missing = missing[1].split(", ") if missing else []
    text = learning.summary(env, table, [0.0], ran, missing, end, invocation, learning.preset_of(opts, env))
    random_policy = re.compile(r"^Random policy .*$", re.M)
    assert random_policy.sub("", text) == random_policy.sub("", committed)

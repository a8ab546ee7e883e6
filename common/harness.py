"""The run harness: what a script's main() does around the algorithm, through a few calls of one Run object.

    run = Run(args, __file__, validate_selection)  # every flag checked (one-line errors) before anything runs
    run.open(device, schedule)               # config.json; a resumed run's checkpoint loaded, or the directory made
    resumed = run.start(parts, rngs)         # a resumed run's parts restored bit for bit; logs, console, signals
    ... the loop: run.tick, run.log_episode, run.log_eval, run.log_session, run.checkpoint_if_due ...
    return run.finish(final_model)           # model_final.pt, DONE; the checkpoints removed

The run directory layout and its files: docs/outputs.md; checkpoints and resume: docs/checkpoints.md.
"""

import dataclasses
import json
import platform
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch

import common
from common import checkpoint, threads
from common.config import pretrain_end, renders, validate
from common.env import make_env
from common.logger import Console, RunLogger, write_mp4
from common.rundir import (
    DONE,
    KEPT_ON_RESTART,
    check_flags,
    create_run_dir,
    lock_run_dir,
    plan_run_dir,
    run_dir_for,
    save_torch,
    write_json,
)

TRAIN_COLUMNS = (
    "step",
    "episode",
    "episode_reward",
    "true_episode_reward",
    "total_feedback",
    "labeled_feedback",
    "actor_loss",
    "actor_entropy",
    "actor_target_entropy",
    "alpha_loss",
    "alpha_value",
    "batch_reward",
    "critic_loss",
    "critic_entropy",
    "critic_entropy_max",
    "critic_entropy_min",
    "critic_norm_entropy",
    "critic_norm_entropy_max",
    "critic_norm_entropy_min",
    "duration",
    "sps",
)
EVAL_COLUMNS = (
    "step",
    "episode",
    "episode_reward",
    "episode_reward_std",
    "true_episode_reward",
    "total_feedback",
    "labeled_feedback",
    "wall_time",
)
SESSION_COLUMNS = (
    "step",
    "session",
    "queries",
    "labeled",
    "total_feedback",
    "labeled_feedback",
    "reward_accuracy",
    "reward_epochs",
    "reward_pearson",
    "reward_spearman",
    "thres_skip",
    "thres_equal",
    "select_time",
    "train_time",
    "relabel_time",
)


@dataclass
class Progress:
    """The loop's counters and the episode in progress, which the logs report; saved in every checkpoint."""

    step: int = 0
    episode: int = 0
    episode_step: int = 0
    done: bool = True
    obs: Optional[np.ndarray] = None  # the observation the next action is chosen from
    episode_reward: Union[float, torch.Tensor] = 0.0  # sum of r_hat over the episode, as each step predicted it
    true_episode_reward: float = 0.0
    recent_true_returns: list = dataclasses.field(default_factory=list)  # of the last 10 episodes: teacher thresholds
    total_feedback: int = 0
    labeled_feedback: int = 0
    sessions: int = 0
    last_eval: float = float("nan")
    last_eval_step: int = -1
    elapsed: float = 0.0  # wall-clock seconds of the run so far, over all its resumes

    def new_episode(self, obs: np.ndarray) -> None:
        """The counters at the start of an episode whose first observation is obs."""
        self.obs, self.done = obs, False
        self.episode, self.episode_step = self.episode + 1, 0
        self.episode_reward = self.true_episode_reward = 0.0

    def state_dict(self) -> dict:
        return dict(dataclasses.asdict(self), episode_reward=float(self.episode_reward))

    def load_state_dict(self, state: dict) -> None:
        vars(self).update(state)


def load_preload(args, obs_dim: int, act_dim: int):
    """The labelled pairs of the --preload-labels stores (sa1, sa2, labels), None without any; ValueError for
    segments of another length or size than this run's."""
    from common.human import LabelStore

    stores = [LabelStore(Path(path)) for path in args.preload_labels]
    pairs = [pairs for pairs in (store.pairs() for store in stores) if pairs is not None]
    if not pairs:
        return None
    sa1, sa2, labels = (np.concatenate(parts) for parts in zip(*pairs))
    shape = (args.segment, obs_dim + act_dim)
    if sa1.shape[1:] != shape:
        raise ValueError(f"--preload-labels holds segments of shape {sa1.shape[1:]}; this run's are {shape}")
    return sa1, sa2, labels


def precision_warning(precision: str, device: torch.device) -> Optional[str]:
    """The warning of a bf16 run on a CPU that emulates bf16, else None."""
    if precision == "bf16" and device.type == "cpu" and not common.native_bf16():
        return f"warning: --precision bf16: {common.BF16_SLOW}; --precision fp32 is faster"
    return None


def fail(script: str, message: str) -> None:
    """The one-line error of a bad input, before anything is written: argparse's form and exit status 2."""
    print(f"{script}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


class Run:
    """One run of a script: its directory, config.json, logs and console, checkpoints and stop signals, the labeller.
    `args` are resolved; `validate_own(args)` raises ValueError for a variant's own bad flags. The
    constructor checks every flag and plans the run directory; a finished run has `finished` set (its summary in
    `summary`) and nothing else to do."""

    def __init__(self, args, script_file: str, validate_own=lambda args: None, train_columns=TRAIN_COLUMNS):
        self.args, self.script, self.train_columns = args, Path(script_file).name, train_columns
        self.variant = Path(script_file).stem + (f"_{args.tag}" if args.tag else "")
        self.feedback = getattr(args, "max_feedback", 0)  # sac_true_reward asks for none: runs/.../feedback0/
        try:
            check_flags(args)
            common.use_renderer(renders(args))  # before the first environment imports dm_control
            self.env = make_env(args.env, args.seed)
            validate(args, self.env.episode_length)
            validate_own(args)
            self.dir = run_dir_for(args.output_dir, args.env, self.variant, self.feedback, args.seed)
            self.plan = self.planned()
        except ValueError as err:
            self.fail(str(err))
        self.finished = self.plan == "finished"
        if self.finished:
            print(f"{self.dir} holds a finished run (DONE); nothing to do (--overwrite runs it again)", file=sys.stderr)
            self.summary = json.loads((self.dir / DONE).read_text())

    def planned(self) -> str:
        """What the run directory calls for now (rundir.plan_run_dir): planned once unlocked, again under the lock."""
        return plan_run_dir(self.dir, self.args.overwrite, self.args.resume, dataclasses.asdict(self.args))

    def fail(self, message: str) -> None:
        fail(self.script, message)

    def configuration(self, device: torch.device, schedule: list) -> dict:
        """The run's config.json: every flag, where and how it runs, and the feedback schedule it will follow
        ((step, queries) per session; none without feedback). Warns when the budget does not fit into the run."""
        args, asked = self.args, sum(n for _, n in schedule)
        if self.feedback and asked < self.feedback:
            print(
                f"warning: only {len(schedule)} feedback sessions fit before --num-train-steps {args.num_train_steps}: "
                f"{asked} of the {self.feedback} queries of --max-feedback will be asked",
                file=sys.stderr,
            )
        config = dict(dataclasses.asdict(args), variant=self.variant, run_dir=str(self.dir), device=str(device))
        config.update(episode_length=self.env.episode_length, python=platform.python_version())
        config.update(torch=torch.__version__, threads=torch.get_num_threads(), cpu=common.cpu_kind())
        if self.feedback:
            config.update(sessions=len(schedule), session_steps=[s for s, _ in schedule])
            config.update(session_queries=[n for _, n in schedule])
        return config

    def open(self, device: torch.device, schedule: list = ()) -> None:
        """Prints the configuration, then loads the checkpoint of a resumed run (self.saved) or creates the run
        directory of a new one and writes its config.json (self.saved None)."""
        schedule = list(schedule)
        self.plan_sizes = [n for _, n in schedule]  # the queries of each feedback session (the labelling page)
        config = self.configuration(device, schedule)
        print(json.dumps(config, indent=2))
        warning = precision_warning(self.args.precision, device)
        if warning:
            print(warning, file=sys.stderr)
        self.saved = None
        try:  # held until the process ends: no second process in this run directory; then the plan, again, under it
            self.lock = lock_run_dir(self.dir)
            if self.planned() != self.plan:
                raise ValueError(f"run directory {self.dir} changed as this run started; run the command again")
        except ValueError as err:
            self.fail(str(err))
        if self.plan == "resume":
            try:
                self.saved = checkpoint.load(self.dir)
            except ValueError as err:
                self.fail(str(err))
            started = json.loads((self.dir / "config.json").read_text()).get("cpu", config["cpu"])
            if started != config["cpu"]:
                print(
                    f"warning: {self.dir} started on {started} and resumes on {config['cpu']}: another CPU kind's fp32 "
                    "kernels round differently, so the rest of the run will not be bit for bit an uninterrupted run's",
                    file=sys.stderr,
                )
            return
        if self.plan == "restart":
            print(f"{self.dir}: the run stopped before its first checkpoint; starting it over", file=sys.stderr)
        keep = KEPT_ON_RESTART if self.plan == "restart" else ()
        try:
            create_run_dir(self.dir, clear=self.plan == "restart" or self.args.overwrite, keep=keep)
        except OSError as err:
            self.fail(f"cannot create run directory {self.dir}: {err.strerror}")
        write_json(self.dir / "config.json", config)

    def preload_labels(self, obs_dim: int, act_dim: int):
        """The labelled pairs of the --preload-labels stores (load_preload), or None; a mismatch fails in one line."""
        try:
            return load_preload(self.args, obs_dim, act_dim)
        except ValueError as err:
            self.fail(str(err))

    def start(self, parts: dict, rngs: dict) -> bool:
        """Restores a resumed run's parts and random generators (it continues bit for bit), opens the logs (a resume
        truncates them to the checkpoint's rows) and the console, and turns SIGTERM, SIGINT and SIGUSR1 into a
        checkpoint at the next step. `parts` (each with state_dict and load_state_dict) are what a checkpoint saves;
        parts['progress'] is the loop's counters. Returns whether the run was resumed."""
        self.parts, self.rngs, self.progress, args = parts, rngs, parts["progress"], self.args
        if self.saved is not None:
            try:
                checkpoint.restore(parts, rngs, self.saved)
            except ValueError as err:
                self.fail(f"cannot resume: {err}")
            print(f"resuming {self.dir} at step {self.progress.step}", file=sys.stderr)
        # a task with a success signal (Meta-world) also logs `success`: BPref's episode_success and success_rate
        success = ("success",) if self.env.episode_success is not None else ()
        tables = dict(train=self.train_columns + success, eval=EVAL_COLUMNS + success)
        if self.feedback:
            tables.update(sessions=SESSION_COLUMNS + (("inferred",) if args.feedback_mode != "pairs" else ()))
        # a script's own columns: its Args' class attribute extra_columns, {table: names} (pebble_rime.py's)
        tables = {k: v + tuple(getattr(args, "extra_columns", {}).get(k, ())) for k, v in tables.items()}
        resume = (self.saved["log_rows"], self.progress.step) if self.saved is not None else None
        try:
            self.logger = RunLogger(self.dir, tables, resume, self.progress.elapsed, self.wandb_options())
        except ValueError as err:
            self.fail(str(err))
        phases = dict(seed=getattr(args, "num_seed_steps", 0), pretrain=pretrain_end(args), train=args.num_train_steps)
        self.console = Console(phases, self.progress.step, args.progress_every, self.feedback)
        self.stop = checkpoint.catch_stop_signals()  # the loop checks it at every step (checkpoint_if_due)
        return self.saved is not None

    def wandb_options(self):
        """start_wandb's options with --track, else None."""
        a = self.args
        if not a.track:
            return None
        group = a.wandb_group or f"{self.variant}/feedback{self.feedback}"
        name = f"{a.env}/{self.variant}/feedback{self.feedback}/seed{a.seed}"
        config = dataclasses.asdict(a)
        return dict(project=a.wandb_project_name, entity=a.wandb_entity, group=group, name=name, config=config)

    def labeller(self):
        """Who answers this run's queries (--teacher, --show-queries): common.human.Labeller."""
        from common.human import Labeller

        a = self.args
        return Labeller(
            a.teacher, self.dir, a.env, a.seed, a.show_queries, a.label_host, a.label_port, self.stop, a.labels or None
        ).for_run(getattr(a, "feedback_mode", "pairs"), self.plan_sizes)

    def tick(self) -> None:
        p = self.progress
        self.console.tick(p.step, p.last_eval, p.total_feedback)

    def log_episode(self, update_means: dict, target_entropy: Optional[float], duration: float, success=None) -> None:
        """The train.csv row of the episode that just ended (none for the episodes of random seed steps):
        update_means are its updates' mean metrics; target_entropy SAC's (None: no such column); success the
        episode's where the task has one (by default the training env's)."""
        p = self.progress
        threads.watch()  # one thread from here on if another process now keeps a core busy (common/threads.py)
        if p.step <= getattr(self.args, "num_seed_steps", 0):
            return
        row = dict(update_means, step=p.step, episode=p.episode, episode_reward=float(p.episode_reward))
        row.update(true_episode_reward=p.true_episode_reward, total_feedback=p.total_feedback)
        row.update(labeled_feedback=p.labeled_feedback, duration=duration, sps=p.episode_step / duration)
        if self.env.episode_success is not None:
            row.update(success=self.env.episode_success if success is None else success)
        if target_entropy is not None:
            row.update(actor_target_entropy=target_entropy)
        self.logger.log("train", row, p.step)

    def log_eval(self, mean: float, std: float, frames, success: Optional[float] = None) -> None:
        """An evaluation's eval.csv row and console line, its video (frames, or None), its success rate (None: a
        task without success), and progress.last_eval."""
        p, logger = self.progress, self.logger
        if frames is not None:
            (self.dir / "videos").mkdir(exist_ok=True)
            write_mp4(self.dir / "videos" / f"eval_step{p.step}.mp4", frames, 30)
            logger.video("eval/video", frames, p.step)
        p.last_eval, p.last_eval_step = mean, p.step
        row = dict(step=p.step, episode=p.episode, episode_reward=mean, episode_reward_std=std)
        row.update(true_episode_reward=mean, total_feedback=p.total_feedback, labeled_feedback=p.labeled_feedback)
        rate = {} if success is None else dict(success=success)
        logger.log("eval", dict(row, wall_time=time.time() - logger.start, **rate), p.step)
        episodes, line = self.args.num_eval_episodes, "" if success is None else f", success {success:.0%}"
        self.console.line(f"eval at step {p.step}: return {mean:.1f} +- {std:.1f}{line} over {episodes} episodes")

    def log_session(self, s: dict) -> None:
        """A feedback session's sessions.csv row and console line."""
        self.logger.log("sessions", s, s["step"])
        self.console.line(
            f"session {s['session']} at step {s['step']}: {s['queries']} queries, {s['labeled']} labelled, "
            f"feedback {s['total_feedback']}/{self.feedback}, reward accuracy {s['reward_accuracy']:.3f} after "
            f"{s['reward_epochs']} epochs, r_hat vs true reward: Pearson {s['reward_pearson']:.3f}, Spearman "
            f"{s['reward_spearman']:.3f}, {s['select_time'] + s['train_time'] + s['relabel_time']:.1f} s"
            + (f", {s['inferred']} labels inferred" if "inferred" in s else "")
        )

    def save_checkpoint(self) -> None:
        t = time.time()
        self.progress.elapsed = t - self.logger.start
        size = checkpoint.save(self.dir, checkpoint.snapshot(self.parts, self.rngs, self.logger.row_counts()))
        self.logger.tb.add_scalar("checkpoint/seconds", time.time() - t, self.progress.step)
        self.logger.tb.add_scalar("checkpoint/megabytes", size / 2**20, self.progress.step)

    def checkpoint_if_due(self, stride: int = 1) -> None:
        """At a step boundary, `stride` steps after the last one: a checkpoint each time the step passes a multiple of
        checkpoint_every (the last step's is finish's); after a stop signal a checkpoint, then exit with
        EXIT_PREEMPTED (the same command resumes)."""
        step, every = self.progress.step, self.args.checkpoint_every
        if not self.stop and (step // every == (step - stride) // every or step >= self.args.num_train_steps):
            return
        self.save_checkpoint()
        if self.stop:
            self.logger.close()
            self.console.close()
            print(
                f"stopped by {signal.Signals(self.stop[0]).name} at step {step}; checkpoint written to {self.dir}; run "
                f"the same command to resume",
                file=sys.stderr,
            )
            raise SystemExit(checkpoint.EXIT_PREEMPTED)

    def finish(self, final_model: dict) -> dict:
        """Writes the last checkpoint, model_final.pt and DONE (the run's summary), then removes the checkpoints
        unless --keep-checkpoints."""
        self.save_checkpoint()
        save_torch(self.dir / "model_final.pt", final_model)
        self.logger.close()
        p = self.progress
        summary = dict(step=p.step, episode=p.episode, final_eval_return=p.last_eval)
        summary.update(total_feedback=p.total_feedback, labeled_feedback=p.labeled_feedback, sessions=p.sessions)
        summary.update(wall_time=time.time() - self.logger.start)
        write_json(self.dir / DONE, summary)
        if not self.args.keep_checkpoints:
            checkpoint.remove(self.dir)  # DONE and model_final.pt hold what a finished run is for
        print(json.dumps(summary))
        return summary

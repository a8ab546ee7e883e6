"""Breaks PEBBLE's schedule in pebble_uniform.py on purpose, one mutant at a time, and checks that the
timeline test (tests/test_timeline.py) fails on every one.

    python scripts/mutants.py            # all mutants (about 30 s each on 2 CPU cores)
    python scripts/mutants.py --list     # their names
    python scripts/mutants.py relabel_first_only eval_stochastic

Each mutant is a textual replacement in a copy of the script (the original is never touched); the test
loads the copy through CLEANPEBBLE_TIMELINE_SCRIPT. Exit status 1 if any mutant survives.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "pebble_uniform.py"

# name: (what the break does, text in the script, its replacement). Each text must occur exactly once.
MUTANTS = {
    "target_every_reset_update": (
        "target network updated after every reset update",
        "update_target=i % args.critic_target_update_frequency == 0",
        "update_target=True",
    ),
    "target_every_step": (
        "target network updated at every env step after the first session",
        'metrics.add(agent.update(*buffer.sample(args.batch_size, rngs["replay"]), update_target))',
        'metrics.add(agent.update(*buffer.sample(args.batch_size, rngs["replay"]), True))',
    ),
    "target_odd_steps": (
        "target updates on odd instead of even env steps",
        "update_target = progress.step % args.critic_target_update_frequency == 0",
        "update_target = progress.step % args.critic_target_update_frequency == 1",
    ),
    "pretrain_target_every_step": (
        "target network updated at every pre-training step",
        'pretrain_update(agent, buffer, entropy_stats, args, rngs["replay"], update_target)',
        'pretrain_update(agent, buffer, entropy_stats, args, rngs["replay"], True)',
    ),
    "relabel_first_only": (
        "no relabelling after later sessions",
        "                buffer.relabel(reward_model)\n",
        "                if progress.sessions == 1:\n                    buffer.relabel(reward_model)\n",
    ),
    "relabel_never": ("no relabelling at all", "                buffer.relabel(reward_model)\n", ""),
    "relabel_before_training": (
        "the buffer relabelled before the reward model learns the new labels",
        "                session = feedback_session(\n"
        '                    progress, n, pool, reward_model, prefs, teacher, labeller, args, rngs["queries"]\n'
        "                )\n"
        "                # relabel the replay buffer with the new reward\n                t = time.time()\n"
        "                buffer.relabel(reward_model)\n",
        "                t = time.time()\n                buffer.relabel(reward_model)\n"
        "                session = feedback_session(\n"
        '                    progress, n, pool, reward_model, prefs, teacher, labeller, args, rngs["queries"]\n'
        "                )\n",
    ),
    "relabel_partial": (
        "relabelling skips the newest transition",
        "e = min(s + chunk, self.size)",
        "e = min(s + chunk, self.size - 1)",
    ),
    "eval_stochastic": (
        "stochastic actions in evaluation",
        "agent.act(obs, deterministic=True)",
        "agent.act(obs, deterministic=False)",
    ),
    "train_deterministic": (
        "deterministic actions in training",
        "action = agent.act(progress.obs, deterministic=False)",
        "action = agent.act(progress.obs, deterministic=True)",
    ),
    "no_critic_reset": ("no critic reset at the first session", "                agent.reset_critic()\n", ""),
    "reset_keeps_critic_optimiser": (
        "the critic optimiser survives the reset",
        "        self.critic_opt = adam(self.critic.parameters(), self.args.critic_lr)",
        "        self.critic_opt = getattr(self, 'critic_opt', None) or adam(self.critic.parameters(), "
        "self.args.critic_lr)",
    ),
    "reset_actor_too": (
        "the actor is reset with the critic",
        "        self.critic_target.requires_grad_(False)\n",
        "        self.critic_target.requires_grad_(False)\n        if hasattr(self, 'actor_opt'):\n"
        "            self.actor.apply(orthogonal_init)\n",
    ),
    "reset_alpha_too": (
        "the temperature is reset with the critic",
        "        self.critic_target.requires_grad_(False)\n",
        "        self.critic_target.requires_grad_(False)\n        if hasattr(self, 'log_alpha'):\n"
        "            self.log_alpha.data.fill_(math.log(self.args.init_temperature) + 1)\n",
    ),
    "reset_update_short": (
        "one reset update too few",
        "for i in range(args.reset_update):",
        "for i in range(args.reset_update - 1):",
    ),
    "no_reset_updates": ("no reset updates", "for i in range(args.reset_update):", "for i in range(0):"),
    "seed_steps_one_more": (
        "one more random step",
        "if progress.step < args.num_seed_steps:",
        "if progress.step <= args.num_seed_steps:",
    ),
    "pretrain_from_seed_step": (
        "pre-training starts at num_seed_steps instead of after it",
        "if args.num_seed_steps < progress.step < unsup_end:",
        "if args.num_seed_steps <= progress.step < unsup_end:",
    ),
    "pretrain_extrinsic": (
        "pre-training on the buffer's reward instead of the intrinsic one",
        "agent.update(obs, act, intrinsic, next_obs, not_done, update_target)",
        "agent.update(obs, act, reward, next_obs, not_done, update_target)",
    ),
    "first_session_late": (
        "the first session one step late",
        "step, total = pretrain_end(args), args.reward_batch",
        "step, total = pretrain_end(args) + 1, args.reward_batch",
    ),
    "reset_late": (
        "the critic reset (and pre-training's end) one step late",
        "unsup_end, queries_at = pretrain_end(args), dict(schedule)",
        "unsup_end, queries_at = pretrain_end(args) + 1, dict(schedule)",
    ),
    "first_session_selected": (
        "the first session uses the variant's selector",
        "queries = sample_uniform(pool, n, args, rng) if first else "
        "select_queries(pool, reward_model, prefs, n, args, rng)",
        "queries = select_queries(pool, reward_model, prefs, n, args, rng)",
    ),
    "sessions_one_step_apart_more": (
        "later sessions num_interact + 1 steps apart",
        "        step += args.num_interact\n",
        "        step += args.num_interact + 1\n",
    ),
    "budget_not_clipped": (
        "the last session asks more than the budget left",
        "min(args.reward_batch, args.max_feedback - total)",
        "args.reward_batch",
    ),
    "no_update_at_session_step": (
        "no SAC update at a later session's step",
        "            else:\n                # update the agent: SAC on the learned reward r_hat\n",
        "            elif progress.step not in queries_at:\n"
        "                # update the agent: SAC on the learned reward r_hat\n",
    ),
    "eval_not_at_end": (
        "no evaluation at the end",
        "    if progress.last_eval_step != progress.step:\n",
        "    if False:\n",
    ),
    "reward_training_skipped": (
        "the reward model is not trained at a session",
        "accuracy, epochs = train_reward(reward_model, prefs, args, rng)",
        "accuracy, epochs = float('nan'), 0",
    ),
}


def apply(source: str, name: str) -> str:
    _, old, new = MUTANTS[name]
    count = source.count(old)
    if count != 1:
        raise SystemExit(f"mutant {name}: its text occurs {count} times in {SCRIPT.name} (expected once); update it")
    return source.replace(old, new)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="mutants to run (default: all)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    opts = parser.parse_args()
    if opts.list:
        for name, (what, _, _) in MUTANTS.items():
            print(f"{name:38s} {what}")
        return 0
    names = opts.names or list(MUTANTS)
    unknown = sorted(set(names) - set(MUTANTS))
    if unknown:
        parser.error(f"unknown mutants: {', '.join(unknown)} (see --list)")
    source = SCRIPT.read_text()
    mutated = {name: apply(source, name) for name in names}  # every text checked before anything runs
    survivors = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / SCRIPT.name
        for name in names:
            path.write_text(mutated[name])
            env = dict(os.environ, CLEANPEBBLE_TIMELINE_SCRIPT=str(path))
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "pytest",
                    "-q",
                    "-x",
                    "-p",
                    "no:cacheprovider",
                    "tests/test_timeline.py",
                    "-k",
                    "pebble_uniform",
                ],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
            )
            killed = proc.returncode != 0
            failed = [line.split(" - ")[0] for line in proc.stdout.splitlines() if line.startswith("FAILED")]
            print(
                f"{'killed ' if killed else 'SURVIVED'} {name:38s} {MUTANTS[name][0]}"
                + (f"  [{', '.join(f.split('::')[-1] for f in failed)}]" if failed else ""),
                flush=True,
            )
            if not killed:
                survivors.append(name)
    print(
        f"{len(names) - len(survivors)} of {len(names)} mutants killed"
        + (f"; survived: {survivors}" if survivors else "")
    )
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())

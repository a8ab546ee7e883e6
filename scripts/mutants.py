"""Breaks the code on purpose, one mutant at a time, and checks that a test fails on every one: PEBBLE's schedule
in pebble_uniform.py against the timeline test (tests/test_timeline.py), the mechanisms of QPA, SURF and RUNE
against tests/test_rivals.py, king-of-the-hill against tests/test_king.py, PrefPPO's PPO against
tests/test_pref_ppo.py, every script's query selection against tests/test_selection.py.

    python scripts/mutants.py            # all mutants (about 30 s each on 2 CPU cores; a rival's about 5 s)
    python scripts/mutants.py --list     # their names
    python scripts/mutants.py relabel_first_only eval_stochastic qpa_her_share_swapped

Each mutant is a textual replacement in a copy of the script (the original is never touched); the test loads the
copy through CLEANPEBBLE_TIMELINE_SCRIPT (a baseline mutant), CLEANPEBBLE_RIVALS_DIR (a folder with copies of
the three rivals, one of them mutated), CLEANPEBBLE_KING_SCRIPT or CLEANPEBBLE_PPO_SCRIPT. Exit status 1 if any
mutant survives.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from bit_identity import checkout  # noqa: E402

SCRIPT = ROOT / "pebble_uniform.py"

# the loop's relabelling line
RELABEL = "                buffer.relabel(reward_model)  # the replay buffer relabelled with the new reward\n"
# name: (what the break does, text in the script, its replacement). Each text must occur exactly once.
MUTANTS = {
    "target_every_reset_update": (
        "target network updated after every reset update",
        "update_target=i % args.critic_target_update_frequency == 0",
        "update_target=True",
    ),
    "target_every_step": (
        "target network updated at every env step after the first session",
        "metrics.add(agent.update(*batch, update_target))",
        "metrics.add(agent.update(*batch, True))",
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
        RELABEL,
        "                if progress.sessions == 1:\n    " + RELABEL,
    ),
    "relabel_never": ("no relabelling at all", RELABEL, ""),
    "relabel_before_training": (
        "the buffer relabelled before the reward model learns the new labels",
        "                session = feedback_session(\n"
        '                    progress, n, pool, reward_model, prefs, teacher, labeller, args, rngs["queries"]\n'
        "                )\n"
        "                t = time.time()\n" + RELABEL,
        "                t = time.time()\n" + RELABEL + "                session = feedback_session(\n"
        '                    progress, n, pool, reward_model, prefs, teacher, labeller, args, rngs["queries"]\n'
        "                )\n",
    ),
    "relabel_partial": (
        "relabelling skips the newest transition",
        "e = min(s + chunk, self.size)",
        "e = min(s + chunk, self.size - 1)",
    ),
    "train_deterministic": (
        "deterministic actions in training",
        "action = agent.act(progress.obs, deterministic=False)",
        "action = agent.act(progress.obs, deterministic=True)",
    ),
    "no_critic_reset": (
        "no critic reset at the first session",
        "                agent.reset_critic()",
        "                pass",
    ),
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
        "            else:  # update the agent: SAC on the learned reward r_hat\n",
        "            elif progress.step not in queries_at:  # update the agent: SAC on the learned reward r_hat\n",
    ),
    "eval_not_at_end": (
        "no evaluation at the end",
        "    if progress.last_eval_step != progress.step:",
        "    if False:",
    ),
    "reward_training_skipped": (
        "the reward model is not trained at a session",
        "accuracy, epochs = train_reward(reward_model, prefs, args, rng)",
        "accuracy, epochs = float('nan'), 0",
    ),
}


RIVALS = ("pebble_qpa.py", "pebble_surf.py", "pebble_rune.py", "pebble_rime.py")
# name: (what the break does, script, text in it, its replacement, the tests of tests/test_rivals.py that catch it)
RIVAL_MUTANTS = {
    "qpa_her_share_swapped": (
        "QPA's hybrid batch takes her_ratio uniform and the rest recent",
        "pebble_qpa.py",
        "uniform = buffer.sample(int(args.batch_size * (1 - args.her_ratio)), rng)",
        "uniform = buffer.sample(int(args.batch_size * args.her_ratio), rng)",
        "test_qpa_hybrid",
    ),
    "qpa_hybrid_in_reset_updates": (
        "QPA's reset updates use the hybrid batch",
        "pebble_qpa.py",
        "if reset or progress.total_feedback >= args.max_feedback or window == 0:",
        "if progress.total_feedback >= args.max_feedback or window == 0:",
        "test_qpa_hybrid",
    ),
    "qpa_crops_too_short": (
        "QPA's sub-snippets are 30 to 45 steps",
        "pebble_qpa.py",
        "CROP_CUT = (5, 15)",
        "CROP_CUT = (5, 20)",
        "test_qpa_crops",
    ),
    "qpa_no_early_stop": (
        "QPA's reward training never stops at 98%",
        "pebble_qpa.py",
        "        if (correct / seen).mean().item() >= QPA_STOP_ACCURACY:\n            break",
        "        pass",
        "test_qpa_trains",
    ),
    "qpa_steps_not_per_label": (
        "QPA's step count ignores the number of labels",
        "pebble_qpa.py",
        "    steps = math.ceil(args.reward_update_iters * n / REWARD_MINIBATCH)",
        "    steps = math.ceil(args.reward_update_iters / REWARD_MINIBATCH)",
        "test_qpa_trains",
    ),
    "qpa_pool_of_100": (
        "QPA's pool keeps PEBBLE's 100 episodes",
        "pebble_qpa.py",
        "    pool = QueryPool(\n        args.max_reward_buffer_size,",
        "    pool = QueryPool(\n        QUERY_POOL_EPISODES,",
        "test_qpa_pool",
    ),
    "rune_unbiased_std": (
        "RUNE's bonus uses the unbiased std",
        "pebble_rune.py",
        "std(0, correction=0)",
        "std(0)",
        "test_rune_batch",
    ),
    "rune_beta_grows": (
        "RUNE's beta grows instead of decaying",
        "pebble_rune.py",
        "(1 - args.beta_decay) ** step",
        "(1 + args.beta_decay) ** step",
        "test_rune_bonus",
    ),
    "rune_beta_at_step_0": (
        "RUNE's bonus weight never decays",
        "pebble_rune.py",
        "return obs, act, reward + bonus_weight(args, progress.step) * bonus, next_obs, not_done",
        "return obs, act, reward + bonus_weight(args, 0) * bonus, next_obs, not_done",
        "test_rune_batch",
    ),
    "surf_pseudo_from_whole_segment": (
        "SURF's pseudo-labels come from the whole widened segment",
        "pebble_surf.py",
        "v[:, w : v.shape[1] - w].sum(1)",
        "v.sum(1)",
        "test_surf_pseudo",
    ),
    "surf_no_threshold": (
        "SURF pseudo-labels every unlabelled pair",
        "pebble_surf.py",
        "return side, confidence >= args.threshold_u",
        "return side, confidence >= 0",
        "test_surf_pseudo",
    ),
    "surf_teacher_sees_margins": (
        "SURF's teacher judges the widened segments",
        "pebble_surf.py",
        "ask(queries, shown, pool, progress, teacher, labeller, args, rng)",
        "ask(queries, queries, pool, progress, teacher, labeller, args, rng)",
        "test_surf_session",
    ),
    "surf_unlabelled_index_off": (
        "SURF's unlabelled pairs point at the wrong replay rows",
        "pebble_surf.py",
        "starts = [step - pool.t - ((pool.slot - at[:, 0]) % pool.slots) * T + at[:, 1] for at in (q.at1, q.at2)]",
        "starts = [step - ((pool.slot - at[:, 0]) % pool.slots) * T + at[:, 1] for at in (q.at1, q.at2)]",
        "test_surf_unlabelled",
    ),
    "surf_no_crop_range": (
        "SURF's crops are always segment steps long",
        "pebble_surf.py",
        "length = rng.integers(args.segment - args.crop_range, args.segment + args.crop_range + 1, size=b)",
        "length = rng.integers(args.segment, args.segment + 1, size=b)",
        "test_surf_crops",
    ),
    "surf_half_the_steps": (
        "SURF trains half its reward steps",
        "pebble_surf.py",
        "    steps, ub = math.ceil(args.reward_update_iters * n / REWARD_MINIBATCH), REWARD_MINIBATCH * args.mu",
        "    steps, ub = math.ceil(args.reward_update_iters * n / REWARD_MINIBATCH) // 2, REWARD_MINIBATCH * args.mu",
        "test_surf_trains",
    ),
    "rime_flips_last": (
        "RIME's flipped labels stay flipped after the epoch",
        "pebble_rime.py",
        "        prefs.label[at] = 1 - prefs.label[at]\n        prefs.epochs",
        "        prefs.epochs",
        "test_rime_trains",
    ),
    "rime_alpha_sign": (
        "RIME's threshold subtracts alpha x",
        "pebble_rime.py",
        "+ args.rime_alpha * prefs.loss_max",
        "- args.rime_alpha * prefs.loss_max",
        "test_rime_trusts",
    ),
    "rime_variance_uncapped": (
        "RIME's uncertainty term is not capped at 3",
        "pebble_rime.py",
        "min(beta * prefs.loss_var, 3.0)",
        "beta * prefs.loss_var",
        "test_rime_trusts",
    ),
    "rime_beta_constant": (
        "RIME's beta stays at beta_init",
        "pebble_rime.py",
        "args.rime_beta_init - span / args.rime_k * prefs.epochs",
        "args.rime_beta_init - span / args.rime_k * 0",
        "test_rime_beta",
    ),
    "rime_max_not_running": (
        "RIME's x is the last batch's maximum",
        "pebble_rime.py",
        "self.loss_max += 0.1 * (losses.max() - self.loss_max)",
        "self.loss_max = losses.max()",
        "test_rime_loss",
    ),
    "rime_stats_of_every_pair": (
        "RIME's statistics take every pair's loss, not the trusted ones'",
        "pebble_rime.py",
        "prefs.track(losses[trusted])",
        "prefs.track(losses)",
        "test_rime_trains",
    ),
    "rime_flips_equal": (
        "RIME flips 'equal' labels",
        "pebble_rime.py",
        " & (labels != EQUAL))",
        ")",
        "test_rime_trusts",
    ),
    "rime_trains_on_every_pair": (
        "RIME trains on the untrusted pairs too",
        "pebble_rime.py",
        "np.concatenate([trusted, flipped]) if args.trust",
        "np.concatenate([np.arange(prefs.size), flipped]) if args.trust",
        "test_rime_trains",
    ),
    "rime_no_warmup": (
        "RIME's learning rate has no warm-up",
        "pebble_rime.py",
        "(1.0 if prefs.epochs >= warmup else prefs.epochs / warmup)",
        "1.0",
        "test_rime_warms",
    ),
    "rime_stops_one_epoch_early": (
        "RIME's early stop one epoch sooner",
        "pebble_rime.py",
        "epochs > args.least_reward_update + 1",
        "epochs > args.least_reward_update",
        "test_rime_warms",
    ),
    "rime_mean_member_loss": (
        "RIME's loss averages the members' losses, not their preferences",
        "pebble_rime.py",
        "np.logaddexp.reduce(-np.logaddexp(0, s * diff), axis=0) - np.log(len(diff))",
        "(-np.logaddexp(0, s * diff)).mean(0)",
        "test_rime_pair",
    ),
    "rime_warm_start_unscaled": (
        "RIME's warm-start target is the plain z-score",
        "pebble_rime.py",
        "return z / ((extremes - stats.mean) / stats.std).abs().max()",
        "return z",
        "test_rime_warm_start_target",
    ),
    "rime_extremes_forgotten": (
        "RIME's warm start keeps only the last batch's least distance",
        "pebble_rime.py",
        'low.minimum(sac["critic_entropy_min"])',
        'sac["critic_entropy_min"]',
        "test_rime_warm_start_fits",
    ),
    "rime_witness_of_the_noisy_teacher": (
        "RIME's wrong labels judged against the noisy teacher itself, not the exact one",
        "pebble_rime.py",
        "self.wrong = labels != exact.label(",
        "self.wrong = labels != self.teacher.label(",
        "test_rimes_witness",
    ),
    "rime_witness_draws_from_the_run": (
        "RIME's witness draws its exact labels from the run's generator",
        "pebble_rime.py",
        "exact.label(r1[kept], r2[kept], np.random.default_rng(0))",
        "exact.label(r1[kept], r2[kept], rng)",
        "test_rimes_witness",
    ),
    "rime_wrong_not_checkpointed": (
        "RIME's wrong-label marks left out of the checkpoint",
        "pebble_rime.py",
        'ROWS = PreferenceBuffer.ROWS + ("wrong",)',
        "ROWS = PreferenceBuffer.ROWS",
        "test_rime_counts",
    ),
}

# king-of-the-hill's budget accounting (the shared code of every script, tested on pebble_uniform.py): name: (what the
# break does, text, replacement), tested by tests/test_king.py's fast tests on the copy (CLEANPEBBLE_KING_SCRIPT)
KING_MUTANTS = {
    "king_budget_counts_inferred": (
        "the inferred labels count as answers given",
        "progress.labeled_feedback += len(labels) - inferred  # answers that gave a label",
        "progress.labeled_feedback += len(labels)",
    ),
}
# breaks of the helpers in common/ that every script calls: name: (what the break does, the file, text, replacement,
# the tests that must fail), tested in a copy of the tree (the scripts import common/ from beside them)
KING_TESTS, BASELINE_TIMELINE = (
    ["tests/test_king.py", "-m", "not slow"],
    ["tests/test_timeline.py", "-k", "pebble_uniform"],
)
COMMON_MUTANTS = {
    "eval_stochastic": (
        "stochastic actions in evaluation",
        "common/env.py",
        "agent.act(obs, deterministic=True)",
        "agent.act(obs, deterministic=False)",
        BASELINE_TIMELINE,
    ),
    "king_champion_never_changes": (
        "a preferred challenger does not become the champion",
        "common/feedback.py",
        "champion = k if labels[0] == 1 else champion",
        "champion = champion",
        KING_TESTS,
    ),
    "king_infers_through_equals": (
        "an 'equal' answer orders the challenger above the champion",
        "common/feedback.py",
        "if labels[0] in (0, 1):  # 'equal' (EQUAL) orders nothing",
        "if True:",
        KING_TESTS,
    ),
    "king_cap_longest_first": (
        "the cap keeps the inferences resting on the most answers",
        "common/feedback.py",
        "return sorted(out, key=lambda t: (t[2], t[0], t[1]))",
        "return sorted(out, key=lambda t: (-t[2], t[0], t[1]))",
        KING_TESTS,
    ),
    "sequential_defender_is_the_winner": (
        "sequential pairwise keeps the winner as the defender (root pairwise, not SeqRank's sequential)",
        "common/feedback.py",
        "        if latest:\n            champion = k",
        "        if latest:\n            pass",
        KING_TESTS,
    ),
    "sequential_is_pairs": (
        "--feedback-mode sequential asks its queries as pairs",
        "common/feedback.py",
        'CHAINS = ("king", "sequential")',
        'CHAINS = ("king",)',
        KING_TESTS,
    ),
    "king_closure_skips_two_answer_paths": (
        "paths of two answers infer nothing",
        "common/feedback.py",
        "if d >= 2 and frozenset((top, w)) not in asked",
        "if d >= 3 and frozenset((top, w)) not in asked",
        KING_TESTS,
    ),
}


def replaced(source: str, old: str, new: str, name: str, where: str) -> str:
    count = source.count(old)
    if count != 1:
        raise SystemExit(f"mutant {name}: its text occurs {count} times in {where} (expected once); update it")
    return source.replace(old, new)


def apply(source: str, name: str) -> str:
    _, old, new = MUTANTS[name]
    return replaced(source, old, new, name, SCRIPT.name)


# pref_ppo.py's PPO, schedule and presets broken: (what the break does, text, replacement), tested by
# tests/test_pref_ppo.py's fast tests on the copy (CLEANPEBBLE_PPO_SCRIPT)
PPO_MUTANTS = {
    "ppo_gae_crosses_episodes": (
        "GAE bootstraps across an episode's end",
        "delta = self.reward[t] + gamma * (1 - next_start) * next_value - self.values[t]",
        "delta = self.reward[t] + gamma * next_value - self.values[t]",
    ),
    "ppo_gae_no_lambda": (
        "GAE without lambda (Monte Carlo advantages)",
        "gae = delta + gamma * lam * (1 - next_start) * gae",
        "gae = delta + gamma * (1 - next_start) * gae",
    ),
    "ppo_advantages_not_normalised": (
        "advantages not normalised per minibatch",
        "advantage = (adv[i] - adv[i].mean()) / (adv[i].std() + ADVANTAGE_EPSILON)",
        "advantage = adv[i]",
    ),
    "ppo_surrogate_max": (
        "the clipped surrogate takes the max, not the min",
        "policy_loss = -torch.min(advantage * ratio, advantage * ratio.clamp(1 - clip, 1 + clip)).mean()",
        "policy_loss = -torch.max(advantage * ratio, advantage * ratio.clamp(1 - clip, 1 + clip)).mean()",
    ),
    "ppo_gsde_std_not_squared": (
        "gSDE's variance uses std, not std^2",
        "variance = latent.detach().pow(2) @ self.log_std.exp().pow(2)",
        "variance = latent.detach().pow(2) @ self.log_std.exp()",
    ),
    "ppo_obs_variance_no_cross_term": (
        "the observations' running variance drops the mean-shift term",
        "self.var = (self.var * self.count + b_var * b + delta**2 * self.count * b / n) / n",
        "self.var = (self.var * self.count + b_var * b) / n",
    ),
    "ppo_obs_not_clipped": (
        "normalised observations not clipped to [-10, 10]",
        "return np.clip((x - self.mean) / np.sqrt(self.var + OBS_EPSILON), -OBS_CLIP, OBS_CLIP).astype(np.float32)",
        "return ((x - self.mean) / np.sqrt(self.var + OBS_EPSILON)).astype(np.float32)",
    ),
    "ppo_session_at_the_last_step": (
        "a feedback session at the run's last timestep",
        "args.n_envs * episode_length, args.num_train_steps, args.n_envs",
        "args.n_envs * episode_length, args.num_train_steps + 1, args.n_envs",
    ),
    "ppo_first_session_too_early": (
        "the first session at the rollout boundary before pre-training ends",
        "return -(-args.num_unsup_steps // rollout_length(args)) * rollout_length(args)",
        "return args.num_unsup_steps // rollout_length(args) * rollout_length(args)",
    ),
    "ppo_presets_lose_to_argparse": (
        "train_PrefPPO.py's argparse defaults override the env's script values",
        "else {}, own, scripts, PPO_DEFAULTS):",
        "else {}, own, PPO_DEFAULTS, scripts):",
    ),
    "ppo_evaluation_not_clipped": (
        "the evaluation's mean action not clipped to [-1, 1]",
        "return self.policy.distribution(x)[0][0].clamp(-1, 1).cpu().numpy()",
        "return self.policy.distribution(x)[0][0].cpu().numpy()",
    ),
}
PPO_SCRIPT = ROOT / "pref_ppo.py"

# Each script's own query selection reversed, shifted or drawn from the wrong pool: (what, script, text,
# replacement), tested by tests/test_selection.py on a folder of copies of every script with a selector
# (CLEANPEBBLE_SELECTION_DIR); that test fails if a script with a selector has no mutant here.
MOST_DISPUTED = 'chosen = np.argsort(-disagreement(model, candidates), kind="stable")[:n]'
LEAST_DISPUTED = 'chosen = np.argsort(disagreement(model, candidates), kind="stable")[:n]'
UNIFORM = "    return sample_uniform(pool, n, args, rng)\n"
SELECTION_MUTANTS = {
    "uniform_second_segment_copies_the_first": (
        "uniform pairs whose second segment is a copy of the first",
        "pebble_uniform.py",
        UNIFORM,
        "    q = sample_uniform(pool, n, args, rng)\n    return Queries(q.sa1, q.sa1, q.r1, q.r1, q.at1, q.at1)\n",
    ),
    "ppo_uniform_shifted": (
        "pref_ppo's uniform draw shifted by one pair",
        "pref_ppo.py",
        UNIFORM,
        "    return Queries(*(part[1:] for part in sample_uniform(pool, n + 1, args, rng)))\n",
    ),
    "disagreement_least_disputed": (
        "the least disputed candidates",
        "pebble_disagreement.py",
        MOST_DISPUTED,
        LEAST_DISPUTED,
    ),
    "rune_least_disputed": (
        "RUNE takes the least disputed candidates",
        "pebble_rune.py",
        MOST_DISPUTED,
        LEAST_DISPUTED,
    ),
    "surf_least_disputed": (
        "SURF takes the least disputed candidates",
        "pebble_surf.py",
        MOST_DISPUTED,
        LEAST_DISPUTED,
    ),
    "rime_least_disputed": (
        "RIME takes the least disputed candidates",
        "pebble_rime.py",
        MOST_DISPUTED,
        LEAST_DISPUTED,
    ),
    "surf_judged_on_centres": (
        "SURF ranks its candidates by their centres, not the widened segments",
        "pebble_surf.py",
        "disagreement(model, candidates)",
        "disagreement(model, candidates._replace(sa1=candidates.sa1[:, args.dataaug_window : -args.dataaug_window], "
        "sa2=candidates.sa2[:, args.dataaug_window : -args.dataaug_window]))",
    ),
    "entropy_most_certain": (
        "the most certain candidates",
        "pebble_entropy.py",
        'np.argsort(-mean_member_entropy(model, candidates), kind="stable")',
        'np.argsort(mean_member_entropy(model, candidates), kind="stable")',
    ),
    "extreme_groups_swapped": (
        "least-disputed firsts paired with most-disputed seconds",
        "pebble_extreme_disagreement.py",
        "    return order[:n], order[::-1][:n]",
        "    return order[::-1][:n], order[:n]",
    ),
    "kcenter_nearest_first": (
        "greedy k-center takes the nearest candidate",
        "pebble_kcenter.py",
        "        picks.append(int(np.argmax(nearest)))  # first index on ties",
        "        picks.append(int(np.argmin(np.where(nearest < 0, np.inf, nearest))))",
    ),
    "minmax_budget_by_cluster_size": (
        "minmax picks spread in proportion to the clusters' sizes, not equally",
        "pebble_minmax_kmeans.py",
        "    shares = split_budget(np.bincount(labels, minlength=k), n)",
        "    shares = np.round(np.bincount(labels, minlength=k) / len(labels) * n).astype(int)",
    ),
    "fixed_centroids_one_cluster": (
        "fixed centroids: every candidate in the first cluster",
        "pebble_fixed_centroids.py",
        "    labels, centres = runs[best_attempt(scores, args.score)]",
        "    labels, centres = runs[best_attempt(scores, args.score)]\n    labels = np.zeros_like(labels)",
    ),
    "qpa_whole_history": (
        "QPA draws from PEBBLE's 100-episode pool, not the last max_reward_buffer_size",
        "pebble_qpa.py",
        "        args.max_reward_buffer_size, env.episode_length, env.obs_dim",
        "        QUERY_POOL_EPISODES, env.episode_length, env.obs_dim",
    ),
}
SELECTORS = sorted({script for _, script, _, _ in SELECTION_MUTANTS.values()})
TABLES = (MUTANTS, RIVAL_MUTANTS, KING_MUTANTS, PPO_MUTANTS, COMMON_MUTANTS, SELECTION_MUTANTS)  # by where it goes


def job(name: str, tmp: Path) -> tuple:
    """Writes the mutant's copies under tmp; returns the pytest arguments, environment and folder that test it."""
    if name in COMMON_MUTANTS:
        _, where, old, new, tests = COMMON_MUTANTS[name]
        tree = tmp / f"tree-{name}"
        checkout(None, tree)  # the working tree's files
        (tree / where).write_text(replaced((ROOT / where).read_text(), old, new, name, where))
        return tests, {}, tree
    if name in PPO_MUTANTS:
        path = tmp / PPO_SCRIPT.name
        _, old, new = PPO_MUTANTS[name]
        path.write_text(replaced(PPO_SCRIPT.read_text(), old, new, name, PPO_SCRIPT.name))
        return ["tests/test_pref_ppo.py", "-m", "not slow"], dict(CLEANPEBBLE_PPO_SCRIPT=str(path)), ROOT
    if name in KING_MUTANTS:
        path = tmp / SCRIPT.name
        _, old, new = KING_MUTANTS[name]
        path.write_text(replaced(SCRIPT.read_text(), old, new, name, SCRIPT.name))
        return KING_TESTS, dict(CLEANPEBBLE_KING_SCRIPT=str(path)), ROOT
    if name in SELECTION_MUTANTS:
        _, script, old, new = SELECTION_MUTANTS[name]
        for selector in SELECTORS:
            source = (ROOT / selector).read_text()
            (tmp / selector).write_text(replaced(source, old, new, name, selector) if selector == script else source)
        return ["tests/test_selection.py"], dict(CLEANPEBBLE_SELECTION_DIR=str(tmp)), ROOT
    if name in MUTANTS:
        path = tmp / SCRIPT.name
        path.write_text(apply(SCRIPT.read_text(), name))
        return BASELINE_TIMELINE, dict(CLEANPEBBLE_TIMELINE_SCRIPT=str(path)), ROOT
    _, script, old, new, tests = RIVAL_MUTANTS[name]
    for rival in RIVALS:
        source = (ROOT / rival).read_text()
        (tmp / rival).write_text(replaced(source, old, new, name, rival) if rival == script else source)
    return ["tests/test_rivals.py", "-k", tests], dict(CLEANPEBBLE_RIVALS_DIR=str(tmp)), ROOT


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="mutants to run (default: all)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    opts = parser.parse_args()
    what = {k: v[0] for table in TABLES for k, v in table.items()}
    if opts.list:
        for name, text in what.items():
            print(f"{name:38s} {text}")
        return 0
    names = opts.names or list(what)
    unknown = sorted(set(names) - set(what))
    if unknown:
        parser.error(f"unknown mutants: {', '.join(unknown)} (see --list)")
    with tempfile.TemporaryDirectory() as tmp:  # every text checked before anything runs
        for name in names:
            job(name, Path(tmp))
    survivors = []
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            tests, env, cwd = job(name, Path(tmp))
            proc = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests],
                cwd=cwd,
                env=dict(os.environ, **env),
                capture_output=True,
                text=True,
            )
        killed = proc.returncode != 0
        failed = [line.split(" - ")[0] for line in proc.stdout.splitlines() if line.startswith("FAILED")]
        print(
            f"{'killed ' if killed else 'SURVIVED'} {name:38s} {what[name]}"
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

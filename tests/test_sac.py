import math

import numpy as np
import pytest
import torch

import pebble_uniform as pu

OBS, ACT = 5, 3


def make_agent(**kw):
    torch.manual_seed(0)
    args = pu.resolve(pu.Args(hidden_dim=32, hidden_depth=2, batch_size=16, **kw))
    return pu.SAC(OBS, ACT, args, torch.device("cpu")), args


def batch(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, OBS, generator=g),
        torch.rand(n, ACT, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g),
        torch.randn(n, OBS, generator=g),
        torch.ones(n, 1),
    )


def test_networks_use_orthogonal_init_and_zero_bias():
    agent, _ = make_agent()
    for layer in [m for m in agent.actor.modules() if isinstance(m, torch.nn.Linear)]:
        w = layer.weight.detach()
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        assert torch.allclose(gram, torch.eye(gram.shape[0]), atol=1e-5)
        assert torch.all(layer.bias == 0)


def test_log_std_is_squashed_into_bounds():
    agent, _ = make_agent()
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.mul_(50)  # push raw outputs far out
        _, log_std = agent.actor(torch.randn(256, OBS) * 10)
    assert log_std.min() >= pu.LOG_STD_MIN and log_std.max() <= pu.LOG_STD_MAX
    assert log_std.min() < -4.9 and log_std.max() > 1.9


def test_sample_log_prob_matches_change_of_variables():
    agent, _ = make_agent()
    obs = torch.randn(64, OBS)
    torch.manual_seed(3)
    a, logp = agent.actor.sample(obs)
    torch.manual_seed(3)
    mu, log_std = agent.actor(obs)
    u = mu + log_std.exp() * torch.randn_like(mu)
    base = torch.distributions.Normal(mu, log_std.exp()).log_prob(u).sum(-1, keepdim=True)
    expected = base - torch.log(1 - torch.tanh(u).pow(2)).sum(-1, keepdim=True)
    assert torch.allclose(a, torch.tanh(u))
    assert torch.allclose(logp, expected, atol=1e-4)


def test_target_value_is_the_soft_bellman_backup():
    agent, args = make_agent(discount=0.9)
    with torch.no_grad():
        agent.log_alpha.fill_(math.log(0.3))
    _, _, r, s2, _ = batch()
    not_done = torch.tensor([[1.0]] * 8 + [[0.0]] * 8)
    torch.manual_seed(11)
    y = agent.target_value(r, s2, not_done)
    torch.manual_seed(11)
    with torch.no_grad():
        a2, logp2 = agent.actor.sample(s2)
        x = torch.cat([s2, a2], -1)
        q = torch.min(agent.critic_target.q1(x), agent.critic_target.q2(x))
        expected = r + 0.9 * not_done * (q - 0.3 * logp2)
    assert torch.allclose(y, expected, atol=1e-6)
    assert torch.allclose(y[8:], r[8:])  # no bootstrap where not_done = 0


def test_update_steps_every_network_and_soft_updates_the_target_only_when_asked():
    agent, args = make_agent()
    target0 = [p.clone() for p in agent.critic_target.parameters()]
    actor0 = [p.clone() for p in agent.actor.parameters()]
    alpha0 = agent.log_alpha.item()
    out = agent.update(*batch(), update_target=False)
    assert all(torch.equal(a, b) for a, b in zip(target0, agent.critic_target.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(actor0, agent.actor.parameters()))
    assert agent.log_alpha.item() != alpha0
    assert set(out) == {"critic_loss", "actor_loss", "alpha_loss", "alpha_value", "actor_entropy", "batch_reward"}
    before = [p.clone() for p in agent.critic_target.parameters()]
    tau = args.critic_tau
    agent.update(*batch(seed=1), update_target=True)
    for t, b, o in zip(agent.critic_target.parameters(), before, agent.critic.parameters()):
        assert torch.allclose(t, b + tau * (o - b), atol=1e-7)
    assert all(p.requires_grad for p in agent.critic.parameters())


def test_alpha_loss_gradient_sign_follows_entropy_gap():
    agent, _ = make_agent(alpha_lr=0.1)
    agent.target_entropy = 1e6  # entropy far below target: alpha must grow
    a0 = agent.log_alpha.item()
    agent.update(*batch(), update_target=False)
    assert agent.log_alpha.item() > a0


def test_reset_critic_keeps_actor_and_alpha():
    agent, _ = make_agent()
    actor = [p.clone() for p in agent.actor.parameters()]
    old = agent.critic
    agent.reset_critic()
    assert agent.critic is not old
    assert all(torch.equal(a, b) for a, b in zip(actor, agent.actor.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(agent.critic.parameters(), agent.critic_target.parameters()))


def test_bf16_update_stays_close_to_fp32():
    losses = {}
    for precision in ("fp32", "bf16"):
        agent, _ = make_agent(precision=precision)
        torch.manual_seed(0)
        losses[precision] = agent.update(*batch(), update_target=True)["critic_loss"].item()
    assert losses["bf16"] == pytest.approx(losses["fp32"], rel=0.05)


def test_bf16_keeps_a_td_error_of_one_hundredth_at_q_near_100():
    """bf16 rounds 100.3 to 100.5 (8-bit mantissa); the heads, the TD target and the loss stay fp32, so a TD
    error of 0.01 reaches the critic loss and its gradient exactly as in fp32."""
    agent, args = make_agent(precision="bf16", discount=0.0)  # discount 0: the TD target is the reward
    with torch.no_grad():
        for q in (agent.critic.q1, agent.critic.q2):
            q[-1].weight.zero_()  # Q = the last bias, whatever the (bf16) hidden layers compute
            q[-1].bias.fill_(100.3)
    obs, act, _, next_obs, not_done = batch()
    reward = torch.full((len(obs), 1), 100.31)
    q1, _ = agent.critic(obs, act)
    with agent.autocast:
        q1_autocast, _ = agent.critic(obs, act)
    assert q1.dtype == q1_autocast.dtype == torch.float32 and torch.allclose(q1_autocast, torch.tensor(100.3))
    loss = agent.update(obs, act, reward, next_obs, not_done, update_target=False)["critic_loss"].item()
    assert loss == pytest.approx(2 * 0.01**2, rel=5e-3)  # one MSE per Q head (fp32 holds 100.31 - 100.3 to 1e-3)
    for q in (agent.critic.q1, agent.critic.q2):
        assert q[-1].bias.grad.item() == pytest.approx(2 * -0.01, rel=5e-3)  # d/db mean((b - y)^2) = 2(b - y)


def test_bf16_actor_and_reward_heads_are_fp32():
    import pebble_uniform as pu_

    agent, args = make_agent(precision="bf16")
    with torch.no_grad():
        agent.actor.net[-1].weight.zero_()
        agent.actor.net[-1].bias.fill_(0.3001)  # bf16 would give 0.30078125
        with agent.autocast:
            mu, _ = agent.actor(torch.randn(4, OBS))
    assert mu.dtype == torch.float32 and torch.allclose(mu, torch.tensor(0.3001), rtol=0, atol=1e-7)
    model = pu_.RewardEnsemble(OBS + ACT, args, torch.device("cpu"))
    with torch.no_grad():
        for m in model.members:
            m[-2].weight.zero_()
            m[-2].bias.fill_(0.1001)
    assert torch.allclose(model.predict(torch.randn(4, OBS + ACT)), torch.tanh(torch.tensor(0.1001)), rtol=0, atol=1e-7)


def test_act_is_in_range_and_deterministic_when_asked():
    agent, _ = make_agent()
    obs = np.random.default_rng(0).normal(size=OBS).astype(np.float32)
    a1, a2 = agent.act(obs, deterministic=True), agent.act(obs, deterministic=True)
    assert a1.shape == (ACT,) and np.array_equal(a1, a2) and np.all(np.abs(a1) <= 1)

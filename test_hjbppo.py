"""Tests for hjbppo.py. Every assertion compares against an independent computation: a hand derivation,
finite differences, a slow reference loop, a closed-form solution, or a plain torch.distributions version."""
import contextlib
import copy
import csv
import importlib.util
import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
from gymnasium.envs.classic_control.pendulum import PendulumEnv
import numpy as np
import pytest
import torch

import hjbppo

pytestmark = pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning")  # v4 tasks: v5 exists
HERE = os.path.dirname(os.path.abspath(__file__))
TINY = ["--num-steps", "128", "--minibatch-size", "64", "--update-epochs", "2", "--eval-episodes", "1"]


@pytest.fixture(autouse=True)
def as_run_by_python(monkeypatch):  # sys.argv as `python hjbppo.py` sets it, for the in-process calls: errors name it
    monkeypatch.setattr(sys, "argv", [os.path.join(HERE, "hjbppo.py")])


def run_args(tmp_path, *extra):
    return hjbppo.parse_args([*TINY, "--run-dir", str(tmp_path), *extra])


def open_text(*parts):
    return Path(*parts).read_text()


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


F32_ULP = float(np.finfo(np.float32).eps)  # 1.19e-7: the spacing of float32 numbers at 1


def assert_close_in_ulps(actual, expected, ulps, what="", scale=None):
    """Two float32 computations of one quantity agree within `ulps` float32 ulps at the scale of what they compare:
    its largest magnitude, or `scale` (a network's weights: the largest of its parameters, since each update moves
    every parameter by rounding errors of the same absolute size, small ones too). Another CPU's kernels round each
    float32 operation differently, by up to an ulp of its result, and the differences add up over the operations
    between, so a tolerance is a count of ulps at the values' scale; an absolute one fails on values far from 1 (an
    obs_var of 81.9 is 2 ulps off in its 1e-5ths)."""
    actual, expected = (np.asarray(torch.as_tensor(v).detach().cpu().double()) for v in (actual, expected))
    scale = max(float(np.abs(expected).max(initial=0.0)) if scale is None else scale, float(np.finfo(np.float32).tiny))
    if os.environ.get("ULPS_REPORT"):
        print(f"ULPS {what}: {float(np.abs(actual - expected).max(initial=0.0)) / (F32_ULP * scale):.1f} of {ulps}")
    np.testing.assert_allclose(actual, expected, rtol=0, atol=ulps * F32_ULP * scale, err_msg=what)


def network_scale(state):
    """The largest magnitude among a state dict's network parameters (the obs_ moments are data, not weights)."""
    return max(float(v.abs().max()) for k, v in state.items() if not k.startswith("obs_") and v.is_floating_point())


def progress_without_timing(run_dir):
    """progress.csv rows less the wall-clock columns, which are the only ones a rerun may change."""
    return [{k: v for k, v in row.items() if k not in hjbppo.TIMING_COLUMNS}
            for row in read_csv(os.path.join(run_dir, "progress.csv"))]


def float64_agent(obs_dim=5, act_dim=2, seed=0, norm_obs=False):
    torch.manual_seed(seed)
    agent = hjbppo.Agent(obs_dim, act_dim, norm_obs).double()
    with torch.no_grad():  # random, non-trivial layers everywhere (the heads start near zero otherwise)
        for p in agent.parameters():
            p.add_(0.3 * torch.randn_like(p))
        agent.obs_mean.copy_(torch.randn(obs_dim))
        agent.obs_var.copy_(torch.rand(obs_dim) + 0.5)
    return agent


# ----------------------------------------------------------------------------- gradients of the critic
def numpy_critic(agent, x):
    """V(x) written out in numpy from the agent's weights: (x - mean) / sqrt(var + 1e-8) if --norm-obs, then
    tanh(W1 . + b1), tanh(W2 . + b2), w3 . + b3. Independent of torch's autograd and of the Agent's forward."""
    W = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in agent.critic if isinstance(m, torch.nn.Linear)]
    h = (x - agent.obs_mean.numpy()) / np.sqrt(agent.obs_var.numpy() + 1e-8) if agent.norm_obs else x
    for w, b in W[:-1]:
        h = np.tanh(h @ w.T + b)
    return (h @ W[-1][0].T + W[-1][1])[..., 0]


@pytest.mark.parametrize("norm_obs", [False, True])
def test_the_critic_is_a_tanh_mlp_and_its_input_gradient_is_its_finite_differences(norm_obs):
    """grad_x V as the HJB residual takes it (the transport term with f = e_i / dt, dt = 1) against central
    differences of the numpy critic: a ReLU critic, a missing normalisation or a wrong gradient all fail."""
    agent = float64_agent(norm_obs=norm_obs)
    x = np.random.default_rng(3).normal(size=(7, 5))
    np.testing.assert_allclose(agent.value(torch.tensor(x)).detach().numpy(), numpy_critic(agent, x), rtol=1e-12)
    h = 1e-6
    for i in range(5):
        e = np.zeros(5)
        e[i] = h
        fd = (numpy_critic(agent, x + e) - numpy_critic(agent, x - e)) / (2 * h)
        xt = torch.tensor(x, requires_grad=True)
        res = hjbppo.hjb_residual(agent.value(xt), xt, torch.tensor(x + e / h), torch.zeros(7), 1.0, 1.0)
        np.testing.assert_allclose(res["paper"].detach().numpy(), fd, rtol=1e-6, atol=1e-8)  # ln(1) V + 0 + grad . e_i


def test_critic_input_gradient_matches_hand_derivation():
    # V(x) = w3 . tanh(W2 tanh(W1 x + b1) + b2) + b3, so
    # grad_x V = W1^T [(1 - h1^2) * (W2^T [(1 - h2^2) * w3])]
    agent = float64_agent()
    W1, b1 = agent.critic[0].weight.detach().numpy(), agent.critic[0].bias.detach().numpy()
    W2, b2 = agent.critic[2].weight.detach().numpy(), agent.critic[2].bias.detach().numpy()
    w3 = agent.critic[4].weight.detach().numpy()[0]
    assert W1.shape == (64, 5) and W2.shape == (64, 64)
    x = np.random.default_rng(0).normal(size=(4, 5))
    xt = torch.tensor(x, requires_grad=True)
    (grad,) = torch.autograd.grad(agent.value(xt).sum(), xt)
    for k in range(4):
        h1 = np.tanh(W1 @ x[k] + b1)
        h2 = np.tanh(W2 @ h1 + b2)
        hand = W1.T @ ((1 - h1**2) * (W2.T @ ((1 - h2**2) * w3)))
        np.testing.assert_allclose(grad[k].numpy(), hand, rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------- the HJB residual, eq. (6)
def residual(critic, x, x_next, rewards, gamma, dt):
    """hjb_residual as minibatch_loss calls it: V from a leaf x."""
    x = x.detach().requires_grad_(True)
    return hjbppo.hjb_residual(critic(x), x, x_next, rewards, gamma, dt)


@pytest.mark.parametrize("form", ["paper", "consistent"])
def test_hjb_residual_linear_critic_by_hand(form):
    w, b = np.array([0.5, -1.0, 2.0]), 0.3
    critic_w = torch.tensor(w)

    def critic(x):  # V(x) = w . x + b, so grad_x V = w everywhere
        return x @ critic_w + b

    rng = np.random.default_rng(1)
    x, x_next, r = rng.normal(size=(6, 3)), rng.normal(size=(6, 3)), rng.normal(size=6)
    gamma, dt = 0.97, 0.05
    per = 1.0 if form == "paper" else dt  # consistent: gamma and R per step, so ln(gamma) / dt and R / dt
    hand = ((x @ w + b) * math.log(gamma) + r) / per + (x_next - x) / dt @ w
    got = residual(critic, torch.tensor(x), torch.tensor(x_next), torch.tensor(r), gamma, dt)[form]
    assert got.shape == (6,)
    np.testing.assert_allclose(got.detach().numpy(), hand, rtol=1e-12)


@pytest.mark.parametrize("form", ["paper", "consistent"])
def test_hjb_residual_vanishes_at_first_order_on_known_solution(form):
    # dx/dt = c x, reward rate -q x^2, discount rate rho per unit time: V(x) = -p x^2 solves
    # -rho V + r + V'(x) c x = 0 with p = q / (rho - 2c). The paper form reads gamma = e^{-rho} and R = r
    # per second; the consistent form reads them per step, gamma = e^{-rho dt} and R = r dt. With exact-flow
    # samples x' = x e^{c dt}, the finite-difference drift is c x + c^2 x dt / 2 + O(dt^2), so either residual
    # is V'(x) c^2 x dt / 2 = -p c^2 x^2 dt + O(dt^2): first order in dt.
    c, q, rho = -0.5, 1.0, -math.log(0.9)
    p = q / (rho - 2 * c)
    x = torch.linspace(-2, 2, 9, dtype=torch.float64)[:, None]

    def critic(z):
        return -p * z[:, 0] ** 2

    residuals = []
    for dt in (0.1, 0.05, 0.025, 0.0125):
        x_next = x * math.exp(c * dt)
        per = 1.0 if form == "paper" else dt
        res = residual(critic, x, x_next, -q * x[:, 0] ** 2 * per, math.exp(-rho * per), dt)[form]
        leading = -p * c**2 * x[:, 0] ** 2 * dt
        assert torch.allclose(res, leading, rtol=0.1, atol=1e-12)
        residuals.append(res.abs().max().item())
    ratios = [a / b for a, b in itertools.pairwise(residuals)]
    assert all(1.9 < r < 2.1 for r in ratios), ratios  # halving dt halves the residual


def mse_f_of(agent, obs, next_obs, rewards, lam):
    return lam * residual(agent.value, obs, next_obs, rewards, 0.99, 0.02)["paper"].pow(2).mean()


def test_mse_f_gradient_reaches_critic_only_and_matches_finite_differences():
    agent = float64_agent(obs_dim=4, norm_obs=True)
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(16, 4, generator=g, dtype=torch.float64)
    next_obs = obs + 0.02 * torch.randn(16, 4, generator=g, dtype=torch.float64)
    rewards = torch.randn(16, generator=g, dtype=torch.float64)
    lam = 0.7
    loss = mse_f_of(agent, obs, next_obs, rewards, lam)
    names = [n for n, _ in agent.named_parameters()]
    grads = torch.autograd.grad(loss, list(agent.parameters()), allow_unused=True)
    rng = np.random.default_rng(0)
    for name, p, grad in zip(names, agent.parameters(), grads):
        if name.startswith("critic"):
            assert grad is not None and grad.abs().sum() > 0, name
            for flat in rng.choice(p.numel(), size=min(8, p.numel()), replace=False):
                idx = np.unravel_index(flat, p.shape)
                with torch.no_grad():
                    old = p[idx].item()
                    p[idx] = old + 1e-6
                plus = mse_f_of(agent, obs, next_obs, rewards, lam).item()
                with torch.no_grad():
                    p[idx] = old - 1e-6
                minus = mse_f_of(agent, obs, next_obs, rewards, lam).item()
                with torch.no_grad():
                    p[idx] = old
                assert grad[idx].item() == pytest.approx((plus - minus) / 2e-6, rel=1e-5, abs=1e-8), name
        else:  # actor: MSE_f must not move the policy
            assert grad is None or torch.count_nonzero(grad) == 0, name


# ----------------------------------------------------------------------------- GAE
def slow_gae(rewards, values, next_values, term, trunc, gamma, lam):
    """A_t as the explicit forward sum over the rest of the episode (or rollout) of (gamma lam)^l delta_{t+l}."""
    T, N = rewards.shape
    adv = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            total = 0.0
            for k in range(t, T):
                delta = rewards[k, n] + gamma * (0.0 if term[k, n] else next_values[k, n]) - values[k, n]
                total += (gamma * lam) ** (k - t) * delta
                if term[k, n] or trunc[k, n]:
                    break
            adv[t, n] = total
    return adv


def test_compute_gae_matches_slow_reference():
    rng = np.random.default_rng(0)
    T, N = 40, 3
    rewards, values, next_values = rng.normal(size=(T, N)), rng.normal(size=(T, N)), rng.normal(size=(T, N))
    term, trunc = rng.random((T, N)) < 0.1, rng.random((T, N)) < 0.1
    assert term.any() and trunc.any() and (term & trunc).sum() < term.sum()
    adv, ret = hjbppo.compute_gae(*map(torch.tensor, (rewards, values, next_values, term, trunc)), 0.99, 0.95)
    ref = slow_gae(rewards, values, next_values, term, trunc, 0.99, 0.95)
    np.testing.assert_allclose(adv.numpy(), ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ret.numpy(), ref + values, rtol=1e-10, atol=1e-12)


def test_compute_gae_by_hand():
    # One env, three steps; step 1 truncates (bootstraps from V(x_2) = 5) and stops the recursion.
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [1.5]])
    nv = torch.tensor([[1.0], [5.0], [4.0]])
    term = torch.tensor([[False], [False], [True]])
    trunc = torch.tensor([[False], [True], [False]])
    g, lam = 0.9, 0.5
    d0, d1, d2 = 1 + g * 1.0 - 0.5, 2 + g * 5.0 - 1.0, 3 - 1.5
    adv, _ = hjbppo.compute_gae(r, v, nv, term, trunc, g, lam)
    assert adv[:, 0].tolist() == pytest.approx([d0 + g * lam * d1, d1, d2])
    one, _ = hjbppo.compute_gae(r[:1], v[:1], nv[:1], term[:1], trunc[:1], g, lam)  # a one-step rollout: A = delta
    assert one[:, 0].tolist() == pytest.approx([d0])


# ----------------------------------------------------------------------------- clipped objective
@pytest.mark.parametrize("ratio,adv,clipped", [
    (1.1, 2.0, False), (1.5, 2.0, True), (0.5, 2.0, False),   # A > 0: clipped only above 1 + eps
    (0.9, -2.0, False), (0.5, -2.0, True), (1.5, -2.0, False),  # A < 0: clipped only below 1 - eps
])
def test_clipped_surrogate_loss_value_and_gradient(ratio, adv, clipped):
    eps = 0.2
    old = torch.tensor([-1.3])
    new = (old + math.log(ratio)).requires_grad_(True)
    loss = hjbppo.clipped_surrogate_loss(new, old, torch.tensor([adv]), eps)
    expected = -min(ratio * adv, min(max(ratio, 1 - eps), 1 + eps) * adv)
    assert loss.item() == pytest.approx(expected)
    (grad,) = torch.autograd.grad(loss, new)
    # d(-ratio * A)/d(logprob) = -ratio * A where unclipped; zero where the clip is active
    assert grad.item() == pytest.approx(0.0 if clipped else -ratio * adv)


# ----------------------------------------------------------------------------- the fast path equals a plain one
@pytest.mark.parametrize("norm_adv", ["--norm-adv", "--no-norm-adv"])
def test_minibatch_loss_and_step_equal_plain_reference(tmp_path, norm_adv):
    args = run_args(tmp_path, "--lambda-hjb", "0.3", "--ent-coef", "0.01", norm_adv)
    agent = float64_agent(obs_dim=5, act_dim=2, seed=4, norm_obs=True)
    g = torch.Generator().manual_seed(5)
    B = 64
    mb = {k: torch.randn(B, *shape, generator=g, dtype=torch.float64) for k, shape in
          (("obs", (5,)), ("actions", (2,)), ("advantages", ()), ("returns", ()), ("values", ()), ("rewards", ()))}
    mb["next_obs"] = mb["obs"] + 0.02 * torch.randn(B, 5, generator=g, dtype=torch.float64)
    mb["logprobs"] = -2.0 + 0.1 * torch.randn(B, generator=g, dtype=torch.float64)
    dt = args.dt = 0.02

    # plain reference: torch.distributions, explicit formulas, autograd.grad
    dist = torch.distributions.Normal(agent.mean(mb["obs"]), agent.actor_logstd.exp())
    logprob = dist.log_prob(mb["actions"]).sum(-1)
    entropy = dist.entropy().sum(-1).mean()
    adv = mb["advantages"]
    if norm_adv == "--norm-adv":  # SB3's: per minibatch, std with Bessel's correction
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = (logprob - mb["logprobs"]).exp()
    pg = torch.max(-adv * ratio, -adv * ratio.clamp(0.8, 1.2)).mean()
    mse_u = ((agent.value(mb["obs"]) - mb["returns"]) ** 2).mean()
    x = mb["obs"].clone().requires_grad_(True)
    (gx,) = torch.autograd.grad(agent.value(x).sum(), x, create_graph=True)
    res = agent.value(x) * math.log(0.99) + mb["rewards"] + (gx * (mb["next_obs"] - mb["obs"]) / dt).sum(-1)
    mse_f = (res**2).mean()
    res_consistent = (agent.value(x) * math.log(0.99) + mb["rewards"]) / dt + (gx * (mb["next_obs"] - mb["obs"])
                                                                             / dt).sum(-1)
    ref_loss = pg + 0.5 * mse_u + 0.3 * mse_f - 0.01 * entropy
    ref_grads = torch.autograd.grad(ref_loss, list(agent.parameters()))

    for actor in (agent, float64_agent(obs_dim=5, act_dim=2, seed=4, norm_obs=False)):  # the rollout's numpy actor
        rollout_mean = hjbppo.numpy_policy_mean(actor)(mb["obs"].numpy())
        np.testing.assert_allclose(rollout_mean, actor.mean(mb["obs"]).detach().numpy(), rtol=1e-10, atol=1e-12)

    params_before = {name: p.detach().clone() for name, p in agent.named_parameters()}
    loss, parts, got_logprob = hjbppo.minibatch_loss(agent, mb, args)
    assert torch.allclose(got_logprob, logprob, rtol=1e-12)
    assert torch.allclose(hjbppo.gaussian_entropy(agent.actor_logstd), entropy, rtol=1e-12)
    assert set(parts) == {"mse_u", "policy_loss", "mse_f", "mse_f_paper", "mse_f_consistent"}
    for got, ref in ((loss, ref_loss), (parts["mse_u"], mse_u), (parts["mse_f"], mse_f), (parts["mse_f_paper"], mse_f),
                     (parts["mse_f_consistent"], (res_consistent**2).mean()), (parts["policy_loss"], pg)):
        assert got.item() == pytest.approx(ref.item(), rel=1e-10)
    grads = torch.autograd.grad(loss, list(agent.parameters()))
    for got, ref in zip(grads, ref_grads):
        assert torch.allclose(got, ref, rtol=1e-9, atol=1e-12)

    # three optimizer steps as train() takes them (flat buffers, fused Adam, foreach clipping) against a plain
    # per-layer Adam with for-loop clipping, on an untouched copy of the agent
    plain = copy.deepcopy(agent)
    fast_opt = hjbppo.make_optimizer(agent, args)
    flat_params = [p for group in fast_opt.param_groups for p in group["params"]]
    plain_actor = [*plain.actor_mean.parameters(), plain.actor_logstd]
    plain_opt = torch.optim.Adam([{"params": plain_actor, "lr": 3e-4},
                                  {"params": list(plain.critic.parameters()), "lr": 3e-4}], eps=1e-5, foreach=False)
    for _ in range(3):
        fast_opt.zero_grad(set_to_none=False)
        hjbppo.minibatch_loss(agent, mb, args)[0].backward()
        torch.nn.utils.clip_grad_norm_(flat_params, 0.5, foreach=True)
        fast_opt.step()
        plain_opt.zero_grad()
        hjbppo.minibatch_loss(plain, mb, args)[0].backward()
        torch.nn.utils.clip_grad_norm_(list(plain.parameters()), 0.5, foreach=False)
        plain_opt.step()
    for (name, a), b in zip(agent.named_parameters(), plain.parameters()):
        assert not torch.equal(a, params_before[name]), name  # every parameter moved
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-14), name


def leaf_with_grad(grad):
    p = torch.zeros_like(grad, requires_grad=True)
    p.grad = grad.clone()
    return p


def clip(params, max_norm, mode):  # clip_gradients' logged columns as (norms, scales), each [actor, critic]
    out = hjbppo.clip_gradients(params, max_norm, mode)
    assert set(out) == {"grad_norm_actor", "grad_norm_critic", "clip_scale_actor", "clip_scale_critic"}
    return (torch.stack([out["grad_norm_actor"], out["grad_norm_critic"]]),
            torch.stack([out["clip_scale_actor"], out["clip_scale_critic"]]))


@pytest.mark.parametrize("mode", ["joint", "apart"])
def test_clip_gradients_by_hand_and_against_clip_grad_norm(mode):
    """Actor gradient norm 5, critic 12 (13 together), clipped to 0.5: by hand, and against torch's clip_grad_norm_
    once over both (joint) or once per network (apart); gradients under the limit are left alone."""
    grads = [torch.tensor([3.0, 4.0]), torch.tensor([0.0, 12.0, 0.0])]
    params, copies = [leaf_with_grad(g) for g in grads], [leaf_with_grad(g) for g in grads]
    norms, scales = clip(params, 0.5, mode)
    assert norms.tolist() == pytest.approx([5.0, 12.0])
    assert scales.tolist() == pytest.approx([0.5 / 13] * 2 if mode == "joint" else [0.5 / 5, 0.5 / 12], rel=1e-5)
    for group in ([copies] if mode == "joint" else [[c] for c in copies]):
        torch.nn.utils.clip_grad_norm_(group, 0.5)
    for p, c in zip(params, copies):
        assert torch.equal(p.grad, c.grad)
    small = [leaf_with_grad(torch.tensor([0.3, 0.0])), leaf_with_grad(torch.tensor([0.4]))]  # 0.5 together
    _, scales = clip(small, 0.45, mode)
    assert scales.tolist() == pytest.approx([0.45 / 0.5] * 2 if mode == "joint" else [1.0, 1.0], rel=1e-5)
    assert small[1].grad.item() == pytest.approx(0.4 * 0.9 if mode == "joint" else 0.4, rel=1e-5)


@pytest.mark.parametrize("mode", ["joint", "apart"])
def test_clip_gradients_on_seed_rows_clips_each_seed_alone(mode):
    """The batched engine's [K, P] gradients: row k is clipped as seed k's own [P] gradients would be."""
    g = torch.Generator().manual_seed(0)
    rows = [leaf_with_grad(torch.randn(3, n, generator=g) * torch.tensor([[0.1], [1.0], [10.0]])) for n in (4, 6)]
    singles = [[leaf_with_grad(r.grad[k]) for r in rows] for k in range(3)]
    norms, scales = clip(rows, 0.5, mode)
    assert norms.shape == scales.shape == (2, 3)
    for k, params in enumerate(singles):
        one_norms, one_scales = clip(params, 0.5, mode)
        assert torch.allclose(norms[:, k], one_norms) and torch.allclose(scales[:, k], one_scales)
        assert all(torch.allclose(r.grad[k], p.grad) for r, p in zip(rows, params))
    assert scales[:, 0].tolist() == [1.0, 1.0] and (scales[:, 2] < 0.1).all()  # the rows differ: each is its own


def test_at_lambda_zero_the_residual_is_only_logged(tmp_path, monkeypatch):
    """lambda 0: no second-order graph is built, and a residual that overflows (dt = 1e-300) cannot reach the
    loss, which stays PPO's; lambda > 0 builds the graph that the double backward needs."""
    agent, g = float64_agent(), torch.Generator().manual_seed(3)
    mb = {k: torch.randn(8, *shape, generator=g, dtype=torch.float64) for k, shape in (
        ("obs", (5,)), ("actions", (2,)), ("advantages", ()), ("returns", ()), ("values", ()), ("rewards", ()),
        ("logprobs", ()))}
    mb["next_obs"] = mb["obs"] + 1.0
    graphs, residual = [], hjbppo.hjb_residual
    monkeypatch.setattr(hjbppo, "hjb_residual", lambda *a, **k: (graphs.append(k.get("create_graph", True)),
                                                                 residual(*a, **k))[1])
    losses = {}
    for lam in ("0", "0.5"):
        args = run_args(tmp_path, "--lambda-hjb", lam)
        args.dt = 1e-300
        losses[lam], parts, _ = hjbppo.minibatch_loss(agent, mb, args)
        assert math.isinf(parts["mse_f"].item())
    assert graphs == [False, True]
    assert math.isfinite(losses["0"].item()) and not math.isfinite(losses["0.5"].item())


class SeedStack:
    """K agents behind the [K, B, ...] interface of the seed-batched engine, by a plain loop over the seeds."""

    def __init__(self, agents):
        self.agents, self.actor_logstd = agents, torch.stack([a.actor_logstd for a in agents])

    def mean(self, x):
        return torch.stack([a.mean(x[k]) for k, a in enumerate(self.agents)])

    def value(self, x):
        return torch.stack([a.value(x[k]) for k, a in enumerate(self.agents)])


def test_the_math_on_seed_rows_is_each_seeds_own(tmp_path):
    """minibatch_loss (log-probability, advantage normalisation, clipped objective, MSE_u, both residuals, entropy)
    and mean_losses on [K, B, ...] tensors, the batched engine's, against K calls on each seed's [B, ...] slice."""
    args = run_args(tmp_path, "--lambda-hjb", "0.3", "--ent-coef", "0.01")
    args.dt, K, B = 0.02, 3, 16
    agents = [float64_agent(obs_dim=5, act_dim=2, seed=k) for k in range(K)]
    g = torch.Generator().manual_seed(9)
    mb = {k: torch.randn(K, B, *shape, generator=g, dtype=torch.float64) * scale for k, shape, scale in (
        ("obs", (5,), 1), ("actions", (2,), 1), ("advantages", (), 1), ("returns", (), 1), ("values", (), 1),
        ("rewards", (), 1), ("logprobs", (), 0.1))}
    mb["advantages"] += torch.arange(K, dtype=torch.float64)[:, None] * 3  # seeds of other advantage means
    mb["next_obs"] = mb["obs"] + 0.02 * torch.randn(K, B, 5, generator=g, dtype=torch.float64)
    loss, parts, logprob = hjbppo.minibatch_loss(SeedStack(agents), mb, args)
    assert loss.shape == logprob.shape[:1] == (K,) and all(v.shape == (K,) for v in parts.values())
    for k, agent in enumerate(agents):
        one_loss, one_parts, one_logprob = hjbppo.minibatch_loss(agent, {n: v[k] for n, v in mb.items()}, args)
        assert torch.allclose(loss[k], one_loss, rtol=1e-12) and torch.allclose(logprob[k], one_logprob, rtol=1e-12)
        assert all(torch.allclose(parts[n][k], one_parts[n], rtol=1e-12) for n in parts)
    rows = [{n: v + i for n, v in parts.items()} for i in range(4)]  # 4 minibatches of [K] parts
    means = hjbppo.mean_losses([{**r, **dict.fromkeys(("grad_norm_actor", "grad_norm_critic", "clip_scale_actor",
                                                       "clip_scale_critic"), r["mse_u"])} for r in rows])
    for n in parts:
        assert torch.allclose(means[n], parts[n] + 1.5, rtol=1e-12), n  # the mean of v + 0, 1, 2, 3, per seed


@pytest.mark.parametrize("mode", ["joint", "apart"])
def test_update_networks_steps_as_a_plain_loop_with_each_learning_rate_and_clip(tmp_path, mode):
    """update_networks (flat buffers, fused Adam, clip_gradients) against plain per-layer Adam at alpha_1 (actor)
    and alpha_2 (critic) with torch's clip_grad_norm_ over both networks or over each; and its logged clip columns."""
    args = run_args(tmp_path, "--lambda-hjb", "0.3", "--critic-learning-rate", "1e-3", "--clip-grad", mode,
                    "--minibatch-size", "32", "--update-epochs", "2")
    args.dt, B = 0.02, 64
    agent = float64_agent(obs_dim=5, act_dim=2, seed=6)
    plain = copy.deepcopy(agent)
    g = torch.Generator().manual_seed(7)
    batch = {k: torch.randn(B, *shape, generator=g, dtype=torch.float64) for k, shape in
             (("obs", (5,)), ("actions", (2,)), ("advantages", ()), ("returns", ()), ("values", ()), ("rewards", ()))}
    batch["next_obs"] = batch["obs"] + 0.02 * torch.randn(B, 5, generator=g, dtype=torch.float64)
    batch["logprobs"] = -2.0 + 0.1 * torch.randn(B, generator=g, dtype=torch.float64)
    perms = [torch.randperm(B, generator=g) for _ in range(2)]
    losses, _ = hjbppo.update_networks(agent, hjbppo.make_optimizer(agent, args), batch, perms, args)
    actor, critic = [*plain.actor_mean.parameters(), plain.actor_logstd], list(plain.critic.parameters())
    opt = torch.optim.Adam([{"params": actor, "lr": 3e-4}, {"params": critic, "lr": 1e-3}], eps=1e-5, foreach=False)
    logged = []
    for perm in perms:
        for start in (0, 32):
            opt.zero_grad()
            hjbppo.minibatch_loss(plain, {k: v[perm[start:start + 32]] for k, v in batch.items()}, args)[0].backward()
            norms = [torch.linalg.vector_norm(torch.cat([p.grad.reshape(-1) for p in ps])).item()
                     for ps in (actor, critic)]
            if mode == "joint":
                torch.nn.utils.clip_grad_norm_(actor + critic, 0.5, foreach=False)
                scales = [min(1.0, 0.5 / (math.hypot(*norms) + 1e-6))] * 2
            else:
                scales = [min(1.0, 0.5 / (n + 1e-6)) for n in norms]
                for ps in (actor, critic):
                    torch.nn.utils.clip_grad_norm_(ps, 0.5, foreach=False)
            opt.step()
            logged.append(norms + scales)
    for (name, a), b in zip(agent.named_parameters(), plain.parameters()):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12), name
    want = np.mean(logged, axis=0)
    got = [losses[k] for k in ("grad_norm_actor", "grad_norm_critic", "clip_scale_actor", "clip_scale_critic")]
    assert got == pytest.approx(want.tolist(), rel=1e-9)
    assert (got[2] == got[3]) == (mode == "joint") and got[3] < 1.0  # the HJB term's critic gradient is clipped


def test_update_running_moments_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (10, 1, 57)]
    mean, var, count = torch.zeros(4), torch.ones(4), torch.zeros((), dtype=torch.float64)
    for c in chunks:
        mean, var, count = hjbppo.update_running_moments(mean, var, count, torch.tensor(c))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(mean.numpy(), allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(var.numpy(), allx.var(0), rtol=1e-5)
    assert count.item() == len(allx)


# ----------------------------------------------------------------------------- environment
def test_stored_next_obs_at_truncation_is_the_final_obs():
    args = hjbppo.parse_args(["--env-id", "Reacher-v4", "--num-envs", "2"])
    envs = hjbppo.make_envs(args)
    refs = [gym.make("Reacher-v4") for _ in range(2)]
    obs = hjbppo.reset_envs(envs, 7)
    ref_obs = [r.reset(seed=7 + i)[0] for i, r in enumerate(refs)]
    np.testing.assert_allclose(obs, np.stack(ref_obs))
    rng = np.random.default_rng(0)
    for t in range(50):
        action = rng.uniform(-1, 1, size=(2, 2)).astype(np.float32)
        obs, next_obs, _, term, trunc, _ = hjbppo.step_envs(envs, action)
        ref_next = np.stack([r.step(action[i])[0] for i, r in enumerate(refs)])
        np.testing.assert_allclose(next_obs, ref_next)  # the real x_{t+1}, every step
    assert trunc.all() and not term.any()  # Reacher-v4 truncates at 50 steps
    assert not np.allclose(obs, next_obs)  # the returned obs is the next episode's reset obs


def test_collect_rollout_is_a_plain_loop_of_gymnasium_steps():
    """60 steps on 2 Reacher envs (an episode end at 50) against a loop over gym.make envs: a_t = mu(x_t) + sigma
    eps_t stored unclipped and clipped for the env, x_{t+1} the real next obs, float32 buffers as SB3's."""
    args = hjbppo.parse_args(["--env-id", "Reacher-v4", "--num-envs", "2"])
    envs = hjbppo.make_envs(args)
    agent = hjbppo.Agent(envs["envs"][0].observation_space.shape[0], 2)
    with torch.no_grad():
        agent.actor_logstd.fill_(0.5)  # wide enough that the clip to [-1, 1] acts
    eps = torch.randn((60, 2, 2), generator=torch.Generator().manual_seed(3))
    rollout, last_obs, episodes = hjbppo.collect_rollout(envs, agent, hjbppo.reset_envs(envs, 7), eps)
    refs = [gym.make("Reacher-v4") for _ in range(2)]
    obs = np.stack([r.reset(seed=7 + i)[0] for i, r in enumerate(refs)]).astype(np.float32)
    for t in range(60):
        np.testing.assert_array_equal(rollout["obs"][t], obs)
        with torch.no_grad():
            action = (agent.mean(torch.from_numpy(obs)) + agent.actor_logstd.exp() * eps[t]).numpy()
        assert_close_in_ulps(rollout["actions"][t], action, 64, "actions")  # numpy's and torch's kernels: ~4 ulps
        steps = [r.step(np.clip(rollout["actions"][t, i], -1, 1)) for i, r in enumerate(refs)]
        np.testing.assert_array_equal(rollout["next_obs"][t], np.stack([s[0] for s in steps]).astype(np.float32))
        np.testing.assert_array_equal(rollout["rewards"][t], np.array([s[1] for s in steps], np.float32))
        np.testing.assert_array_equal(rollout["truncations"][t], [s[3] for s in steps])
        obs = np.stack([r.reset()[0] if s[2] or s[3] else s[0] for r, s in zip(refs, steps)]).astype(np.float32)
    np.testing.assert_array_equal(last_obs.astype(np.float32), obs)  # the obs to act on next
    assert (np.abs(rollout["actions"]) > 1).any() and [e[0] for e in episodes] == [100, 100]  # (t + 1) * N
    floats, flags = ("obs", "next_obs", "actions", "rewards"), ("terminations", "truncations")
    want = {**dict.fromkeys(floats, np.float32), **dict.fromkeys(flags, bool)}
    assert {k: v.dtype for k, v in rollout.items()} == want


def vector_envs(monkeypatch=None):
    """Gymnasium's own vector stack, which hjbppo.make_envs / reset_envs / step_envs replace (SyncVectorEnv with
    SAME_STEP autoreset inside RecordEpisodeStatistics), behind the same three functions: the reference for the
    lean path. With monkeypatch, hjbppo (and so the batched engine) runs on it."""
    def make(args):
        vector = gym.vector.SyncVectorEnv([lambda: hjbppo.make_env(args.env_id)] * args.num_envs,
                                          autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        return {"envs": vector.envs, "vector": gym.wrappers.vector.RecordEpisodeStatistics(vector),
                "returns": np.zeros(args.num_envs), "lengths": np.zeros(args.num_envs, dtype=int)}  # its own are inside

    def step(envs, actions):
        obs, rewards, terminated, truncated, info = envs["vector"].step(actions)
        ended = np.flatnonzero(terminated | truncated)
        next_obs = obs.copy()
        for i in ended:
            next_obs[i] = info["final_obs"][i]
        return obs, next_obs, rewards, terminated, truncated, [
            (float(info["episode"]["r"][i]), int(info["episode"]["l"][i])) for i in ended]
    functions = {"make_envs": make, "reset_envs": lambda envs, seed: envs["vector"].reset(seed=seed)[0],
                 "step_envs": step}
    for name, f in functions.items() if monkeypatch else ():
        monkeypatch.setattr(hjbppo, name, f)
    return functions


@pytest.mark.parametrize("env_id", ["Hopper-v4", "Reacher-v4"])
def test_step_envs_is_gymnasiums_vector_env_with_episode_statistics(env_id):
    """Random actions on 3 envs: the same obs, final obs, rewards, ends and episode statistics, bit for bit."""
    args = hjbppo.parse_args(["--env-id", env_id, "--num-envs", "3", "--lambda-hjb", "0"])
    ref = vector_envs()
    lean, vector = hjbppo.make_envs(args), ref["make_envs"](args)
    assert np.array_equal(hjbppo.reset_envs(lean, 5), ref["reset_envs"](vector, 5))
    rng, ends = np.random.default_rng(1), 0
    for t in range(300):
        action = rng.uniform(-1, 1, size=(3, *lean["envs"][0].action_space.shape)).astype(np.float32)
        got, want = hjbppo.step_envs(lean, action), ref["step_envs"](vector, action)
        for name, a, b in zip(("obs", "next_obs", "rewards", "terminated", "truncated", "ended"), got, want):
            assert np.array_equal(a, b) and np.asarray(a).dtype == np.asarray(b).dtype, (t, name)
        ends += len(got[5])
    assert ends >= 6  # several episode ends per env (Hopper terminates, Reacher truncates at 50 steps)


@pytest.mark.parametrize("env_id,extra", [("Hopper-v4", []), ("Reacher-v4", ["--num-envs", "2"])])
def test_a_run_on_the_lean_envs_is_the_run_on_gymnasiums_vector_envs(tmp_path, monkeypatch, env_id, extra):
    """A fixed-seed run through hjbppo.step_envs and the same run through Gymnasium's vector stack write the same
    progress.csv (timing aside), episodes.csv, eval.json and model.pt."""
    argv = ["--env-id", env_id, *extra, "--num-steps", "512", "--total-timesteps", "2048", "--eval-episodes", "2",
            "--run-dir", str(tmp_path)]
    lean = hjbppo.train(hjbppo.parse_args([*argv, "--run-name", "lean"]))
    with monkeypatch.context() as m:
        vector_envs(m)
        vector = hjbppo.train(hjbppo.parse_args([*argv, "--run-name", "vector"]))
    assert_same_run(lean, vector)
    assert len(read_csv(os.path.join(lean, "episodes.csv"))) >= 10


def assert_same_run(a, b):
    assert progress_without_timing(a) == progress_without_timing(b)
    for name in ("episodes.csv", "eval.json"):
        assert open_text(a, name) == open_text(b, name), name
    models = [torch.load(os.path.join(d, "model.pt"), weights_only=True)["agent"] for d in (a, b)]
    assert models[0].keys() == models[1].keys() and all(torch.equal(models[0][k], models[1][k]) for k in models[0])


def test_defaults_are_table_1_and_lambda_is_table_2():
    args = hjbppo.parse_args([])
    assert (args.num_steps, args.learning_rate, args.critic_learning_rate, args.update_epochs,
            args.minibatch_size, args.gamma, args.gae_lambda) == (2048, 3e-4, 3e-4, 10, 64, 0.99, 0.95)
    assert (args.clip_coef, args.ent_coef, args.vf_coef, args.max_grad_norm, args.norm_adv, args.norm_obs,
            args.hjb_form, args.clip_grad) == (0.2, 0.0, 0.5, 0.5, True, False, "paper", "joint")
    assert args.env_id == "Reacher-v4" and args.lambda_hjb == 1.0
    table_2 = {"Ant-v4": 0.1, "HalfCheetah-v4": 0.1, "Humanoid-v4": 1e-4, "HumanoidStandup-v4": 1.0,
               "InvertedPendulum-v4": 1e-4, "InvertedDoublePendulum-v4": 1e-3, "Reacher-v4": 1.0,
               "Swimmer-v4": 1e-4, "Hopper-v4": 0.1, "Walker2d-v4": 0.1}
    assert hjbppo.PAPER_LAMBDA_HJB == table_2
    assert hjbppo.parse_args(["--env-id", "Swimmer-v4"]).lambda_hjb == 1e-4
    assert hjbppo.parse_args(["--env-id", "Swimmer-v4", "--lambda-hjb", "0"]).lambda_hjb == 0


# ----------------------------------------------------------------------------- real runs
@pytest.mark.parametrize("env_id,lam", [("Reacher-v4", "1.0"), ("Reacher-v4", "0"), ("Hopper-v4", "0.1"),
                                        ("Hopper-v4", "0")])
def test_short_real_run_writes_everything(tmp_path, env_id, lam):
    started = time.time()
    run_dir = hjbppo.train(run_args(tmp_path, "--env-id", env_id, "--lambda-hjb", lam, "--total-timesteps", "256"))
    wall = time.time() - started
    assert sorted(f for f in os.listdir(run_dir) if not f.startswith("events")) == [
        "checkpoint.pt", "config.json", "episodes.csv", "eval.json", "model.pt", "progress.csv", "run.lock"]
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    assert [int(r["global_step"]) for r in rows] == [128, 256]
    for r in rows:
        for col in ("mse_u", "mse_f", "mse_f_paper", "mse_f_consistent", "policy_loss", "entropy", "approx_kl"):
            assert math.isfinite(float(r[col])), col
    assert 0 < sum(float(r["rollout_s"]) + float(r["update_s"]) for r in rows) <= wall  # the test's own clock
    episodes = read_csv(os.path.join(run_dir, "episodes.csv"))
    if env_id == "Reacher-v4":  # only truncations, every 50 steps
        assert [int(e["global_step"]) for e in episodes] == [50, 100, 150, 200, 250]
    else:  # Hopper terminates (falls) well within 128 random steps
        assert episodes and all(int(e["episodic_length"]) < 128 for e in episodes)
        assert sum(int(e["episodic_length"]) for e in episodes) <= 256
    config = json.loads(open_text(run_dir, "config.json"))
    assert config["lambda_hjb"] == float(lam) and config["dt"] == gym.make(env_id).unwrapped.dt
    assert config["versions"]["cpu"] == torch.backends.cpu.get_cpu_capability()  # float32 results depend on it
    assert any(f.startswith("events") for f in os.listdir(run_dir))


def test_run_name_and_consistent_form(tmp_path, capsys):
    run_dir = hjbppo.train(run_args(tmp_path, "--total-timesteps", "256", "--hjb-form", "consistent",
                                    "--run-name", "task/seed1"))
    assert run_dir == str(tmp_path / "task" / "seed1")
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    assert all(r["mse_f"] == r["mse_f_consistent"] != r["mse_f_paper"] for r in rows)  # trains what it names
    with pytest.raises(SystemExit) as exc:  # a named directory is never reused
        run_args(tmp_path, "--run-name", "task/seed1")
    assert exc.value.code == 2 and "exists" in capsys.readouterr().err
    assert hjbppo.train(hjbppo.parse_args(["--resume", run_dir, "--total-timesteps", "384"])) == run_dir  # but resumed
    assert [int(r["update"]) for r in read_csv(os.path.join(run_dir, "progress.csv"))] == [1, 2, 3]


def test_a_seed_fixes_the_run_and_another_seed_changes_every_draw(tmp_path):
    """Runs are deterministic per seed (the bit-for-bit comparisons rest on it), and --seed reaches every draw:
    seed 2 changes the first episodes (env and noise) and the losses (weights and minibatch orders). --norm-obs
    starts at mean 0, variance 1 (the identity), so its first update is the plain run's and its second is not."""
    dirs = [hjbppo.train(run_args(tmp_path / str(i), "--total-timesteps", "256", "--norm-obs", "--seed", seed))
            for i, seed in enumerate(("1", "1", "2"))]
    a, b, c = (progress_without_timing(d) for d in dirs)
    assert a == b and len(a) == 2
    plain = progress_without_timing(hjbppo.train(run_args(tmp_path / "plain", "--total-timesteps", "256")))
    assert plain[0] == a[0] and plain[1]["mse_u"] != a[1]["mse_u"]
    episodes = [[e["episodic_return"] for e in read_csv(os.path.join(d, "episodes.csv"))] for d in dirs]
    assert episodes[0] == episodes[1] and len(episodes[0]) == 5 and episodes[2] != episodes[0]
    assert all(r[col] != q[col] for r, q in zip(a, c) for col in ("mse_u", "policy_loss", "approx_kl", "mse_f"))


def test_num_envs_multiplies_the_batch(tmp_path):
    run_dir = hjbppo.train(run_args(tmp_path, "--total-timesteps", "1024", "--num-envs", "2", "--learning-rate", "1e-3",
                                    "--critic-learning-rate", "5e-4"))
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    assert [int(r["global_step"]) for r in rows] == [256, 512, 768, 1024]  # 128 steps x 2 envs per update
    assert [float(r["learning_rate"]) for r in rows] == [1e-3] * 4  # the actor's alpha_1, constant as SB3's
    episodes = read_csv(os.path.join(run_dir, "episodes.csv"))
    assert len(episodes) == 2 * (1024 // 2 // 50)  # each env finishes a 50-step Reacher episode every 50 steps


def test_deleting_the_hjbppo_lines_leaves_the_ppo_that_lambda_zero_runs(tmp_path):
    """The HJBPPO tags are the exact diff: hjbppo.py less every line holding "# HJBPPO" is a PPO with no trace of the
    HJB term, and its fixed-seed run equals `hjbppo.py --lambda-hjb 0` in every column both log and in episodes.csv."""
    import ast

    lines = open_text(HERE, "hjbppo.py").splitlines(keepends=True)
    ppo = "".join(line for line in lines if "# HJBPPO" not in line)
    assert len(lines) - len(ppo.splitlines()) > 30  # the residual, the loss term, dt, the logs, the flags
    def hjb_words(source):  # every name, attribute, function, argument, keyword and string but the docstrings and
        tree = ast.parse(source)  # the file tag that names HJB, its residual, MSE_f or dt
        docstrings = {id(f.body[0].value) for f in ast.walk(tree) if isinstance(f, (ast.Module, ast.ClassDef, ast.FunctionDef))
                      and ast.get_docstring(f) is not None}
        words = [getattr(n, a) for n in ast.walk(tree) for a in ("id", "attr", "name", "arg")
                 if isinstance(getattr(n, a, None), str)]
        words += [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
                  and id(n) not in docstrings and n.value != hjbppo.FORMAT]
        return [w for w in words if re.search(r"hjb|mse_f|\bdt\b|residual", w, re.IGNORECASE)]
    assert not hjb_words(ppo), hjb_words(ppo)
    assert {"hjb_residual", "lambda_hjb", "dt", "mse_f", "losses/hjb_loss"} - {"losses/hjb_loss"} <= set(
        hjb_words("".join(lines)))  # the same search finds them in hjbppo.py
    (tmp_path / "ppo.py").write_text(ppo)
    helped = subprocess.run([sys.executable, str(tmp_path / "ppo.py"), "--help"], capture_output=True, text=True)
    assert helped.returncode == 0 and "PPO-Clipped" in helped.stdout and not re.search(r"hjb|mse_f", helped.stdout,
                                                                                        re.IGNORECASE)
    argv = ["--env-id", "Reacher-v4", "--total-timesteps", "3072", "--num-steps", "1024", "--eval-episodes", "2",
            "--run-dir", str(tmp_path)]
    for script, name, extra in (("ppo.py", "stripped", []), (os.path.join(HERE, "hjbppo.py"), "ref",
                                                             ["--lambda-hjb", "0"])):
        proc = subprocess.run([sys.executable, str(tmp_path / script), *argv, "--run-name", name, *extra],
                              capture_output=True, text=True, check=False)
        assert proc.returncode == 0, proc.stderr
    stripped, ref = (progress_without_timing(tmp_path / name) for name in ("stripped", "ref"))
    assert set(ref[0]) - set(stripped[0]) == {"mse_f", "mse_f_paper", "mse_f_consistent"}
    assert [{k: r[k] for k in stripped[0]} for r in ref] == stripped and len(stripped) == 3
    for name in ("episodes.csv", "eval.json"):
        assert open_text(tmp_path, "stripped", name) == open_text(tmp_path, "ref", name)
    proc = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), "--resume", str(tmp_path / "stripped"),
                           "--total-timesteps", "4096"], capture_output=True, text=True, check=False)
    refused = "stripped/config.json (KeyError 'dt'); pass a run this program wrote"  # its flags lack the HJB term's
    assert proc.returncode == 2 and refused in proc.stderr, proc.stderr  # one line
    assert proc.stderr.count("\n") == 1 and json.loads(open_text(tmp_path, "stripped", "config.json"))["engine"] == "ppo.py"


def test_at_lambda_zero_training_does_not_depend_on_dt(tmp_path):
    """lambda = 0 and a huge mse_f-only difference (dt) leave training unchanged: MSE_f is only logged."""
    dirs = [hjbppo.train(run_args(tmp_path / dt, "--total-timesteps", "256", "--lambda-hjb", "0", "--dt", dt))
            for dt in ("0.02", "0.0001")]
    a, b = (read_csv(os.path.join(d, "progress.csv")) for d in dirs)
    for col in ("mse_u", "policy_loss", "approx_kl", "episodic_return"):
        assert [r[col] for r in a] == [r[col] for r in b]
    assert [r["mse_f"] for r in a] != [r["mse_f"] for r in b]


# ----------------------------------------------------------------------------- bad input
BAD_INPUTS = [
    (["--env-id", "NoSuchEnv-v0", "--lambda-hjb", "1"], "unknown environment"),
    (["--env-id", "CartPole-v1", "--lambda-hjb", "1"], "continuous (Box)"),
    (["--env-id", "MountainCarContinuous-v0", "--lambda-hjb", "1"], "--dt"),
    (["--env-id", "Pendulum-v1"], "pass --lambda-hjb"),
    (["--lambda-hjb", "-1"], "--lambda-hjb must be >= 0"),
    (["--gamma", "0"], "--gamma must lie in (0, 1]"),
    (["--gamma", "1.5"], "--gamma must lie in (0, 1]"),
    (["--num-steps", "32", "--minibatch-size", "64"], "--minibatch-size must not exceed the rollout (32 steps)"),
    (["--num-steps", "0"], "--num-steps must be positive"),
    (["--total-timesteps", "-5"], "--total-timesteps"),
    (["--dt", "0"], "--dt must be positive"),
    (["--seed", "-1"], "--seed must lie in [0, "),
    (["--seed", str(2**32 - 1)], "--seed must lie in [0, "),
    (["--vf-coef", "-1"], "--vf-coef must be >= 0"),
    (["--lambda-hjb", "inf"], "--lambda-hjb must be finite, got inf"),
    (["--learning-rate", "inf"], "--learning-rate must be finite, got inf"),
    (["--total-timesteps", "2048.5"], "argument --total-timesteps: 2048.5 is not a whole number"),
    (["--total-timesteps", "lots"], "argument --total-timesteps: invalid integer value: 'lots'"),
    (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    (["--resume", "a", "--eval", "b"], "argument --eval: not allowed with argument --resume"),
    (["--eval", "a", "--eval-episodes", "0"], "--eval-episodes must be positive, got 0"),
    pytest.param(["--env-id", "BipedalWalker-v3", "--lambda-hjb", "0"], "needs a package that is not installed: Box2D",
                 marks=pytest.mark.skipif(bool(importlib.util.find_spec("Box2D")), reason="Box2D is installed here")),
    (["--device", "foo"], "--device foo is not usable here"),
    pytest.param(["--device", "cuda"], "--device cuda is not usable here",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this torch has CUDA: cuda is usable")),
]


def test_integral_floats_are_integers_as_cleanrl_users_type_them():
    args = hjbppo.parse_args(["--total-timesteps", "1e6", "--num-steps", "2_048", "--seed", "3.0"])
    assert (args.total_timesteps, args.num_steps, args.seed) == (1_000_000, 2048, 3)
    assert all(type(v) is int for v in (args.total_timesteps, args.num_steps, args.seed))


@pytest.mark.parametrize("argv,message", BAD_INPUTS)
def test_bad_input_one_line_error_exit_2_nothing_written(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        hjbppo.train(hjbppo.parse_args([*argv, "--run-dir", str(tmp_path / "runs")]))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("hjbppo.py: error:")]
    assert len(errors) == 1 and message in errors[0], err
    assert not (tmp_path / "runs").exists()


def test_bad_machine_one_line_error_exit_2_nothing_written(tmp_path, capsys, monkeypatch):
    (tmp_path / "a_file").write_text("")
    for argv, message in ((["--run-dir", str(tmp_path / "a_file" / "runs")], "cannot be created"),):
        with pytest.raises(SystemExit) as exc:
            hjbppo.train(hjbppo.parse_args(argv))
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and message in err[0], err
    proc = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), "--capture-video", "--run-dir",
                           str(tmp_path / "runs")], capture_output=True, text=True, check=False,
                          env={**os.environ, "MUJOCO_GL": "no-such-backend"})
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "MUJOCO_GL=egl" in proc.stderr, proc.stderr
    find_spec = importlib.util.find_spec  # a machine without wandb: --track says so before anything is written
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else find_spec(name, *a))
    with pytest.raises(SystemExit) as exc:
        hjbppo.parse_args(["--track", "--run-dir", str(tmp_path / "runs")])
    assert exc.value.code == 2 and capsys.readouterr().err == (
        "hjbppo.py: error: --track needs wandb: pip install -r requirements-extras.txt, or drop --track\n")
    assert sorted(os.listdir(tmp_path)) == ["a_file"]


def test_track_mirrors_the_logs_to_an_offline_wandb_run_that_a_resume_continues(tmp_path):
    """CleanRL's --track, with no network (WANDB_MODE=offline): W&B's run holds the run's arguments and the TensorBoard
    scalars (each update's mse_u, as progress.csv has it, in float32), and a resume continues the same W&B run id."""
    argv = [sys.executable, os.path.join(HERE, "hjbppo.py"), "--env-id", "Pendulum-v1", "--lambda-hjb", "1",
            "--num-steps", "64", "--minibatch-size", "64", "--update-epochs", "1", "--eval-episodes", "1"]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    first = subprocess.run([*argv, "--total-timesteps", "128", "--track", "--exp-name", "tracked", "--run-dir", "runs"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    (run,) = (tmp_path / "runs").iterdir()
    assert re.fullmatch(r"Pendulum-v1__tracked__1__\d+", run.name)
    again = subprocess.run([*argv[:2], "--resume", str(run), "--total-timesteps", "256"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "resuming" in again.stdout, again.stderr
    wandb_id = json.loads(open_text(run, "config.json"))["wandb_id"]
    offline = sorted((tmp_path / "wandb").glob("offline-run-*"))
    assert [d.name.rsplit("-", 1)[1] for d in offline] == [wandb_id, wandb_id]
    logged = [b"".join(f.read_bytes() for f in d.glob("*.wandb")) for d in offline]
    assert all(b"losses/mse_u" in data and b"lambda_hjb" in data for data in logged)
    for row in read_csv(run / "progress.csv"):  # updates 1-2 in the first W&B session, 3-4 in the resumed one
        assert str(np.float32(row["mse_u"])).encode() in logged[int(row["update"]) > 2], row  # float32, as TensorBoard


def test_a_sigkilled_tracked_run_keeps_every_update_in_tensorboard_and_wandb_only_the_resumed_ones(tmp_path):
    """docs/usage.md's statement of what W&B loses, offline: the segment a SIGKILL ends leaves W&B nothing (its
    .wandb file holds only its header; W&B's service had it buffered), so W&B's history holds the updates after the
    checkpoint, from the resumed segment; TensorBoard's events and progress.csv hold every update once."""
    argv = [sys.executable, os.path.join(HERE, "hjbppo.py"), "--env-id", "Pendulum-v1", "--lambda-hjb", "1",
            "--num-steps", "64", "--minibatch-size", "64", "--update-epochs", "1", "--eval-episodes", "1",
            "--checkpoint-every", "1", "--total-timesteps", "384", "--track", "--run-dir", "runs", "--run-name", "r"]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    proc = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if line.startswith("update 4/"):  # update 4 logged: the checkpoint holds update 3 or 4
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    again = subprocess.run([*argv[:2], "--resume", str(tmp_path / "runs" / "r")], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    resumed_at = int(re.search(r"resuming \S+ at update (\d+)", again.stdout).group(1))
    killed, resumed = (b"".join(f.read_bytes() for f in d.glob("*.wandb"))
                       for d in sorted((tmp_path / "wandb").glob("offline-run-*")))
    assert len(killed) == 7 and b"losses/mse_u" not in killed
    rows = read_csv(tmp_path / "runs" / "r" / "progress.csv")
    assert [int(r["update"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    for row in rows:
        assert (str(np.float32(row["mse_u"])).encode() in resumed) == (int(row["update"]) > resumed_at), row
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(tmp_path / "runs" / "r"))
    events.Reload()
    assert [e.step for e in events.Scalars("losses/mse_u")] == [int(r["global_step"]) for r in rows]



def test_bad_input_from_the_command_line_has_no_traceback(tmp_path):
    argv = ["--env-id", "CartPole-v1", "--lambda-hjb", "1", "--run-dir", str(tmp_path)]
    proc = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), *argv], capture_output=True, text=True,
                          check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("hjbppo.py: error: CartPole-v1 has a Discrete")
    assert "Traceback" not in proc.stderr and os.listdir(tmp_path) == []


def test_non_finite_loss_stops_with_message_and_keeps_logs(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        hjbppo.train(run_args(tmp_path, "--total-timesteps", "256", "--learning-rate", "1e30"))
    assert exc.value.code == 1
    (run_dir,) = os.listdir(tmp_path)
    (line,) = capsys.readouterr().err.strip().splitlines()[-1:]
    assert "non-finite" in line and line.endswith(f"lower --learning-rate or --lambda-hjb. Logs so far are in "
                                                  f"{tmp_path / run_dir}")
    assert len(read_csv(tmp_path / run_dir / "progress.csv")) >= 1


@pytest.mark.parametrize("every,at", [("2", [2, 4, 5]), ("0", [5])])
def test_checkpoints_every_k_updates_and_at_the_end(tmp_path, monkeypatch, every, at):
    saved, checkpoint = [], hjbppo.checkpoint

    def spy(run, *rest):
        saved.append(run["update"])
        checkpoint(run, *rest)
    monkeypatch.setattr(hjbppo, "checkpoint", spy)
    hjbppo.train(run_args(tmp_path, "--total-timesteps", "640", "--checkpoint-every", every))  # 5 updates of 128
    assert saved == at


# ----------------------------------------------------------------------------- checkpoints, resume, eval
def test_checkpoint_and_model_hold_the_trained_state(tmp_path, monkeypatch):
    """The files against the live run: the networks and Adam's moments as train() left them (captured when the
    run closes), the generators as they stood, and the counts by hand."""
    live, close_run = {}, hjbppo.close_run

    def capture(run, args, agent, obs):
        live.update(agent={k: v.clone() for k, v in agent.state_dict().items()}, optimizer=copy.deepcopy(
            run["optimizer"].state_dict()), torch=torch.get_rng_state(), numpy=np.random.get_state()[1].copy())
        return close_run(run, args, agent, obs)
    monkeypatch.setattr(hjbppo, "close_run", capture)
    run_dir = hjbppo.train(run_args(tmp_path, "--total-timesteps", "384", "--norm-obs"))
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    model = torch.load(os.path.join(run_dir, "model.pt"), weights_only=True)
    assert ckpt["update"] == 3 and ckpt["global_step"] == 384
    assert ckpt["agent"]["obs_count"].item() == 384  # --norm-obs counted every observation of 3 rollouts
    for saved in (ckpt["agent"], model["agent"]):
        assert saved.keys() == live["agent"].keys() and all(torch.equal(saved[k], live["agent"][k]) for k in saved)
    states = list(ckpt["optimizer"]["state"].values())
    assert len(states) == 2 and all(s["step"].item() == 12 for s in states)  # 2 epochs x 2 minibatches x 3 updates
    for saved, state in zip(states, live["optimizer"]["state"].values()):
        assert all(torch.equal(saved[k], state[k]) for k in ("exp_avg", "exp_avg_sq")) and saved["exp_avg"].abs().sum()
    assert torch.equal(ckpt["rng"]["torch"], live["torch"]) and np.array_equal(ckpt["rng"]["numpy"][1], live["numpy"])


def start_cli(*argv):
    return subprocess.Popen([sys.executable, os.path.join(HERE, "hjbppo.py"), *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_rows(tmp_path, n, timeout=180):  # generous: a loaded 2-core machine runs an update in 20 s
    deadline = time.time() + timeout
    while time.time() < deadline:
        if any(len(p.read_text().splitlines()) > n for p in tmp_path.glob("*/progress.csv")):
            return
        time.sleep(0.01)
    raise AssertionError(f"no {n} progress rows within {timeout}s")


@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_mid_rollout_then_resume_completes_every_update_once(tmp_path, signum, code):
    argv = ["--num-steps", "1024", "--minibatch-size", "512", "--update-epochs", "1", "--total-timesteps", "5120",
            "--eval-episodes", "1", "--run-dir", str(tmp_path), "--checkpoint-every", "100"]
    proc = start_cli(*argv)
    wait_for_rows(tmp_path, 1)  # the first update is logged; interrupt during the next rollout
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    (run_dir,) = tmp_path.iterdir()
    assert f"--resume {run_dir}" in err
    ckpt = hjbppo.load_file(str(run_dir), need="checkpoint")
    done = ckpt["update"]
    assert 1 <= done < 5 and ckpt["global_step"] == 1024 * done
    assert len(read_csv(run_dir / "progress.csv")) == done  # rows match the checkpoint: nothing to repeat
    proc = start_cli("--resume", str(run_dir))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    rows = read_csv(run_dir / "progress.csv")
    assert [int(r["update"]) for r in rows] == [1, 2, 3, 4, 5]
    assert int(rows[-1]["global_step"]) == 5120
    steps = [int(e["global_step"]) for e in read_csv(run_dir / "episodes.csv")]
    assert steps == sorted(steps) and len(steps) == len(set(steps))


def test_second_signal_exits_at_once_and_keeps_the_previous_checkpoint(tmp_path):
    # 800 minibatch steps make each update phase last about a second. The first signal lands in update 2's
    # rollout or update phase; after one signal alone the run would finish and log update 2.
    proc = start_cli("--num-steps", "1024", "--minibatch-size", "64", "--update-epochs", "50", "--total-timesteps",
                     "102400", "--run-dir", str(tmp_path), "--checkpoint-every", "1")
    wait_for_rows(tmp_path, 1)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    (run_dir,) = tmp_path.iterdir()
    assert len(read_csv(run_dir / "progress.csv")) == 1  # update 2 was cut short, not finished
    ckpt = hjbppo.load_file(str(run_dir), need="checkpoint")  # the previous checkpoint, intact
    assert ckpt["update"] == 1 and ckpt["global_step"] == 1024


def test_only_tensorboards_thread_is_quieted_another_threads_error_still_prints(tmp_path):
    """The hook that keeps a full disk to one line (TensorBoard raises its thread's error again in train) must not
    hide an error in any other thread."""
    code = "import threading, hjbppo; t = threading.Thread(target=open, args=(%r, 'w')); t.start(); t.join()"
    proc = subprocess.run([sys.executable, "-c", code % str(tmp_path / "missing" / "f")], capture_output=True,
                          text=True, cwd=HERE, check=False)
    assert "Traceback" in proc.stderr and "FileNotFoundError" in proc.stderr, proc.stderr


AS_ROOT = pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs and mkdir under /proc need root")


@AS_ROOT
def test_a_full_disk_is_one_line_keeps_the_checkpoint_and_resumes_from_a_copy(tmp_path):
    """A real 200 kB tmpfs fills at the second checkpoint (each is ~140 kB): one line naming the file and the cause,
    exit 1, no .tmp left, the last checkpoint whole; resumed from a copy on a disk with space, every update once."""
    import shutil

    disk = tmp_path / "small"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(disk)], check=True)
    try:
        argv = ["--env-id", "Reacher-v4", "--lambda-hjb", "1", "--num-steps", "256", "--total-timesteps", "2560",
                "--update-epochs", "2", "--checkpoint-every", "1", "--eval-episodes", "1"]
        proc = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), *argv, "--run-dir", str(disk),
                               "--run-name", "r"], capture_output=True, text=True, check=False)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        (line,) = proc.stderr.strip().splitlines()
        assert line.startswith(f"hjbppo.py: error: cannot write {disk}/r/") and "No space left on device" in line
        assert f"--resume {disk}/r" in line
        assert not [f for f in os.listdir(disk / "r") if f.endswith(".tmp")]
        saved = torch.load(disk / "r" / "checkpoint.pt", weights_only=True)  # whole, and a real update boundary
        assert saved["update"] >= 1 and saved["global_step"] == 256 * saved["update"]
        shutil.copytree(disk / "r", tmp_path / "copy")
        (disk / "fill").write_bytes(b"")
        with contextlib.suppress(OSError), open(disk / "fill", "wb") as f:  # the rest of the disk, to the last byte
            while True:
                f.write(b"x" * 4096)
        for script, out in (("hjbppo.py", "fresh"), ("benchmarks/batched.py", "batch")):  # config.json cannot be written
            seeds = ["--seeds", "1", "2"] if "batched" in script else ["--run-name", "r"]
            proc = subprocess.run([sys.executable, os.path.join(HERE, script), *argv, *seeds, "--run-dir",
                                   str(disk / out)], capture_output=True, text=True, check=False)
            assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
            (line,) = proc.stderr.strip().splitlines()
            assert f"cannot write {disk}/{out}/" in line and "config.json (No space left on device)" in line
            assert "no checkpoint yet" in line and not list((disk / out).rglob("*.tmp"))
        subprocess.run(["umount", str(disk)], check=True)
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=40k", "tmpfs", str(disk)], check=True)
        logs_only = ["--env-id", "Reacher-v4", "--num-steps", "256", "--total-timesteps", "25600", "--update-epochs",
                     "1", "--checkpoint-every", "0", "--run-dir", str(disk), "--run-name", "logs"]  # the logs fill it
        proc = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), *logs_only], capture_output=True,
                              text=True, check=False)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr  # TensorBoard's thread too
        (line,) = proc.stderr.strip().splitlines()
        assert line.startswith(f"hjbppo.py: error: cannot write the logs in {disk}/logs (No space left on device)")
    finally:
        subprocess.run(["umount", str(disk)], check=True)
    proc = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), "--resume", str(tmp_path / "copy")],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert [int(r["update"]) for r in read_csv(tmp_path / "copy" / "progress.csv")] == list(range(1, 11))


@AS_ROOT
def test_a_disk_that_videos_fill_is_one_line_in_training_and_in_eval(tmp_path):
    """10 MP4s of ~10 kB fill a real 280 kB tmpfs (the run's files take ~220 kB) at the end of training, and again
    under --eval; then eval.json cannot be written. Each is one line naming the file and ffmpeg's cause; a copy of
    the run resumes to the end."""
    import shutil

    disk = tmp_path / "small"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=280k", "tmpfs", str(disk)], check=True)
    script, at = [sys.executable, os.path.join(HERE, "hjbppo.py")], re.escape(str(disk))
    try:
        proc = subprocess.run([*script, "--num-steps", "256", "--total-timesteps", "512", "--capture-video",
                               "--eval-episodes", "10", "--run-dir", str(disk), "--run-name", "r"],
                              capture_output=True, text=True, check=False)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        (line,) = proc.stderr.strip().splitlines()  # moviepy's page of ffmpeg output and RecordVideo's note: gone
        assert re.fullmatch(rf"hjbppo\.py: error: cannot write {at}/r/videos/eval-seed1-episode-\d+\.mp4 \(No space left "
                            rf"on device\); resume with: .* --resume {at}/r", line), line
        shutil.copytree(disk / "r", tmp_path / "copy")
        for extra in (["--capture-video"], []):  # an MP4, then (the disk full to the last byte) eval.json
            if not extra:
                with contextlib.suppress(OSError), open(disk / "fill", "wb") as f:
                    while True:
                        f.write(b"x" * 4096)
            proc = subprocess.run([*script, "--eval", str(disk / "r"), "--eval-episodes", "10", *extra],
                                  capture_output=True, text=True, check=False)
            assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
            file = rf"{at}/r/videos/eval-seed1-episode-\d+\.mp4" if extra else rf"{at}/r/eval\.json"
            assert re.fullmatch(rf"hjbppo\.py: error: cannot write {file} \(No space left on device\); free space, then "
                                "run the same command again", proc.stderr.strip().splitlines()[-1]), proc.stderr
        assert not (disk / "r" / "eval.json").exists()
    finally:
        subprocess.run(["umount", str(disk)], check=True)
    shutil.rmtree(tmp_path / "copy" / "videos")
    proc = subprocess.run([*script, "--resume", str(tmp_path / "copy")], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads((tmp_path / "copy" / "eval.json").read_text())["returns"]) == 10
    assert sorted(os.listdir(tmp_path / "copy" / "videos")) == sorted(f"eval-seed1-episode-{i}.mp4" for i in range(10))
    assert [int(r["update"]) for r in read_csv(tmp_path / "copy" / "progress.csv")] == [1, 2]


@AS_ROOT
def test_a_run_directory_that_cannot_be_created_is_one_line_exit_2(tmp_path):
    """As root os.access calls /proc writable, but mkdir there fails: the real operation is what is checked."""
    proc = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), "--run-dir", "/proc/hjbppo-test",
                           "--total-timesteps", "2048"], capture_output=True, text=True, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("hjbppo.py: error: --run-dir /proc/hjbppo-test") and "cannot be created" in line


def test_resume_after_a_kill_without_checkpoint_redoes_the_lost_updates_once(tmp_path):
    run_dir = hjbppo.train(run_args(tmp_path, "--total-timesteps", "256"))
    early = Path(run_dir, "checkpoint.pt").read_bytes()  # at update 2
    hjbppo.train(hjbppo.parse_args(["--resume", run_dir, "--total-timesteps", "512"]))
    full = progress_without_timing(run_dir)
    full_episodes = read_csv(os.path.join(run_dir, "episodes.csv"))
    alone = hjbppo.train(run_args(tmp_path / "alone", "--total-timesteps", "512"))  # never stopped
    assert full == progress_without_timing(alone) and full_episodes == read_csv(os.path.join(alone, "episodes.csv"))
    with open(os.path.join(run_dir, "checkpoint.pt"), "wb") as f:  # as if killed after update 4, checkpoint at 2
        f.write(early)
    os.remove(os.path.join(run_dir, "eval.json"))  # a run killed there never evaluated
    hjbppo.train(hjbppo.parse_args(["--resume", run_dir, "--total-timesteps", "512"]))
    again = progress_without_timing(run_dir)
    assert [int(r["update"]) for r in again] == [1, 2, 3, 4]
    assert again == full
    assert read_csv(os.path.join(run_dir, "episodes.csv")) == full_episodes
    # TensorBoard, reading all three event files, shows each update and episode once, as the CSVs do
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(run_dir)
    events.Reload()
    assert [e.step for e in events.Scalars("losses/mse_u")] == [int(r["global_step"]) for r in full]
    assert [e.value for e in events.Scalars("losses/mse_u")] == pytest.approx([float(r["mse_u"]) for r in full])
    assert [e.step for e in events.Scalars("charts/episodic_return")] == [int(e["global_step"]) for e in full_episodes]


TASKS = ("HalfCheetah-v4", "Ant-v4", "Reacher-v4", "Swimmer-v4", "InvertedDoublePendulum-v4", "Humanoid-v4",
         "HumanoidStandup-v4", "InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4")


@pytest.mark.parametrize("env_id", TASKS)
def test_envs_state_restores_each_task_bit_for_bit(env_id):
    """Two envs stepped 137 random steps, their state restored into fresh envs reset with another seed: the next 263
    steps (episode ends and their resets included) are the same, bit for bit, as those of the envs left alone."""
    args = hjbppo.parse_args(["--env-id", env_id, "--num-envs", "2", "--lambda-hjb", "0"])
    alone, restored = hjbppo.make_envs(args), hjbppo.make_envs(args)
    obs = hjbppo.reset_envs(alone, 3)
    hjbppo.reset_envs(restored, 99)
    space = alone["envs"][0].action_space
    actions = np.random.default_rng(0).uniform(space.low, space.high, (400, 2, *space.shape)).astype(np.float32)
    for action in actions[:137]:
        obs = hjbppo.step_envs(alone, action)[0]
    assert np.array_equal(hjbppo.restore_envs(restored, hjbppo.envs_state(alone, obs), 99), obs)
    for t, action in enumerate(actions[137:]):
        for name, a, b in zip(("obs", "next_obs", "rewards", "terminated", "truncated", "ended"),
                              hjbppo.step_envs(alone, action), hjbppo.step_envs(restored, action)):
            assert np.array_equal(a, b), (t, name)


def kill_and_resume(tmp_path, script, signum, rows, argv):
    """The run left alone, and the same run stopped by `signum` once `rows` progress rows are logged, then resumed
    by the same command (batched.py) or --resume (hjbppo.py); returns both run directories (per seed)."""
    batched = script.endswith("batched.py")
    out = {}
    for name in ("alone", "stopped"):
        where = ["--run-dir", str(tmp_path / name)] if batched else ["--run-dir", str(tmp_path), "--run-name", name]
        cmd = [sys.executable, os.path.join(HERE, script), *argv, *where]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        progress = tmp_path / name / ("seed2" if batched else "") / "progress.csv"
        while name == "stopped" and proc.poll() is None and not (progress.exists() and
                                                                 len(progress.read_text().splitlines()) > rows):
            time.sleep(0.01)
        if name == "stopped":
            proc.send_signal(signum)
        _, err = proc.communicate(timeout=300)
        if name == "stopped":
            assert proc.returncode == (-signum if signum == signal.SIGKILL else 128 + signum), err
            again = cmd if batched else [sys.executable, os.path.join(HERE, script), "--resume", str(tmp_path / name)]
            resumed = subprocess.run(again, capture_output=True, text=True, check=False, timeout=300)
            assert resumed.returncode == 0 and "resuming" in resumed.stdout, resumed.stderr
        else:
            assert proc.returncode == 0, err
        out[name] = [tmp_path / name / f"seed{k}" for k in (1, 2)] if batched else [tmp_path / name]
    return out


@pytest.mark.parametrize("script,signum,rows", [("hjbppo.py", signal.SIGKILL, 3), ("hjbppo.py", signal.SIGINT, 4),
                                                ("benchmarks/batched.py", signal.SIGKILL, 3),
                                                ("benchmarks/batched.py", signal.SIGTERM, 2)])
def test_a_killed_or_stopped_run_resumes_to_the_run_left_alone(tmp_path, script, signum, rows):
    """HalfCheetah-v4's 1000-step episodes outlive its 512-step rollouts, so the resume starts mid-episode: a SIGKILL
    after a checkpoint (every 2 updates) or a SIGINT/SIGTERM at any point, then the resume, end in the same
    progress.csv (timing aside), episodes.csv, eval.json and model.pt as the run left alone."""
    argv = ["--env-id", "HalfCheetah-v4", "--num-steps", "512", "--minibatch-size", "128", "--update-epochs", "4",
            "--total-timesteps", "4096", "--checkpoint-every", "2", "--eval-episodes", "1"]
    argv += ["--seeds", "1", "2"] if "batched" in script else ["--seed", "3"]
    runs = kill_and_resume(tmp_path, script, signum, rows, argv)
    for alone, stopped in zip(runs["alone"], runs["stopped"], strict=True):
        assert_same_run(alone, stopped)
        assert len(read_csv(alone / "progress.csv")) == 8


LQR = "benchmarks.lqr:LinearQuadratic-v0"


@pytest.mark.parametrize("script", ["hjbppo.py", "benchmarks/batched.py"])
@pytest.mark.parametrize("env_id", ["Pendulum-v1", LQR])
def test_a_killed_classic_control_run_resumes_mid_episode_to_the_run_left_alone(tmp_path, script, env_id):
    """Envs whose state is Python and NumPy: 200-step episodes, 64-step rollouts, so every checkpoint (each update)
    falls mid-episode; SIGKILLed and resumed, the run is the run left alone, and its config.json says where it was
    resumed and that the envs' state was restored exactly."""
    argv = ["--env-id", env_id, "--lambda-hjb", "1", "--num-steps", "64", "--minibatch-size", "32", "--update-epochs",
            "2", "--total-timesteps", "640", "--checkpoint-every", "1", "--eval-episodes", "1"]
    argv += ["--seeds", "1", "2"] if "batched" in script else ["--seed", "3"]
    runs = kill_and_resume(tmp_path, script, signal.SIGKILL, 3, argv)
    for alone, stopped in zip(runs["alone"], runs["stopped"], strict=True):
        assert_same_run(alone, stopped)
        assert len(read_csv(alone / "progress.csv")) == 10
        (resume,) = json.loads((stopped / "config.json").read_text())["resumes"]
        assert resume["env_state"] == "exact" and 2 <= resume["update"] < 10, resume  # killed after 3 rows
        assert resume["global_step"] == 64 * resume["update"] and resume["engine"] in ("hjbppo.py", {
            "name": "benchmarks/batched.py", "seeds": [1, 2]})
        assert "resumes" not in json.loads((alone / "config.json").read_text()) or not json.loads(
            (alone / "config.json").read_text())["resumes"]


class OpaqueStateEnv(PendulumEnv):
    """Pendulum with a part of its state that is no data (as a Box2D world is): the resume cannot restore it."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.world = contextlib.ExitStack()


gym.register("OpaqueState-v0", entry_point=OpaqueStateEnv, max_episode_steps=200)


def test_an_env_state_that_cannot_be_saved_is_named_and_its_episodes_start_afresh(tmp_path, capsys):
    """The checkpoint names the attribute it could not save; the resume says so in one line, resets the envs as a
    new run at that step would (seed + step), and records "fresh episodes"; Pendulum's own state is all saved."""
    argv = ["--env-id", "OpaqueState-v0", "--lambda-hjb", "1", "--num-steps", "64", "--minibatch-size", "32",
            "--update-epochs", "1", "--eval-episodes", "1", "--seed", "5"]
    run = hjbppo.train(run_args(tmp_path, *argv, "--total-timesteps", "128", "--run-name", "o"))
    state = torch.load(os.path.join(run, "checkpoint.pt"), weights_only=True)["envs"]
    assert state["unsaved"] == ["OpaqueStateEnv.world"]
    assert {"state", "last_u", "_np_random"} <= state["envs"][0][-1].keys()  # the unwrapped env's data, by name
    assert state["envs"][0][0]["_elapsed_steps"] == 128  # TimeLimit's count: the episode is under way
    capsys.readouterr()
    os.remove(os.path.join(run, "eval.json"))
    envs = hjbppo.make_envs(run_args(tmp_path, *argv))
    expected = hjbppo.reset_envs(envs, 5 + 128)
    resumed = hjbppo.make_envs(run_args(tmp_path, *argv))
    assert np.array_equal(hjbppo.restore_envs(resumed, state, 5 + 128), expected)
    assert resumed["lengths"][0] == 0 and resumed["exact"] is False
    notes = [line for line in capsys.readouterr().out.splitlines() if "cannot be saved" in line]
    assert notes == ["resume: OpaqueStateEnv.world cannot be saved, so the episodes start afresh (not exact)"]
    hjbppo.train(hjbppo.parse_args(["--resume", run, "--total-timesteps", "192"]))
    (resume,) = json.loads(open_text(run, "config.json"))["resumes"]
    assert (resume["update"], resume["env_state"]) == (2, "fresh episodes")


def start_run(tmp_path, name, *argv):  # in a parent of its own, for wait_for_rows: tmp_path/name/run
    return subprocess.Popen([sys.executable, os.path.join(HERE, "hjbppo.py"), *argv, "--run-dir", str(tmp_path / name),
                             "--run-name", "run"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_a_second_trainer_of_a_live_run_is_refused_in_one_line_and_a_sigkill_frees_the_lock(tmp_path):
    """Two real processes: while a run trains, `--resume` of it exits 2 with one line naming the holder's pid and
    host and writes nothing; the live run ends as the run left alone. SIGKILLed, a run's lock dies with it."""
    argv = ["--env-id", "Pendulum-v1", "--lambda-hjb", "1", "--num-steps", "64", "--minibatch-size", "64",
            "--update-epochs", "1", "--total-timesteps", "25600", "--checkpoint-every", "1", "--eval-episodes", "1"]
    resume = [sys.executable, os.path.join(HERE, "hjbppo.py"), "--resume"]
    assert start_run(tmp_path, "alone", *argv).wait(timeout=300) == 0
    live, run = start_run(tmp_path, "live", *argv), tmp_path / "live" / "run"
    wait_for_rows(tmp_path / "live", 2)
    before = (run / "config.json").stat().st_mtime_ns
    second = subprocess.run([*resume, str(run)], capture_output=True, text=True, timeout=300)
    assert live.poll() is None, "the live run ended before the second process tried it: make it longer"
    assert second.returncode == 2 and second.stdout == "" and second.stderr.splitlines() == [
        f"hjbppo.py: error: {run} is being trained by pid {live.pid} on host {os.uname().nodename}; let it finish "
        "or stop it first"], second.stderr
    assert (run / "config.json").stat().st_mtime_ns == before
    assert live.wait(timeout=300) == 0, live.stderr.read()
    assert_same_run(tmp_path / "alone" / "run", run)
    killed = start_run(tmp_path, "killed", *argv)
    wait_for_rows(tmp_path / "killed", 2)
    killed.kill()
    killed.wait()
    resumed = subprocess.run([*resume, str(tmp_path / "killed" / "run"), "--total-timesteps", "1280"],
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and "resuming" in resumed.stdout, resumed.stderr


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here: --device cuda is tested on a GPU")
def test_cuda_trains_evaluates_and_resumes_to_the_run_left_alone(tmp_path):
    """--device cuda end to end: training, the final evaluation, a SIGKILL after a checkpoint and the resume (the
    device generator restored) give the run left alone; --eval evaluates its model."""
    argv = ["--env-id", "HalfCheetah-v4", "--num-steps", "512", "--minibatch-size", "128", "--update-epochs", "4",
            "--total-timesteps", "4096", "--checkpoint-every", "2", "--eval-episodes", "2", "--seed", "3",
            "--device", "cuda"]
    runs = kill_and_resume(tmp_path, "hjbppo.py", signal.SIGKILL, 3, argv)
    (alone,), (stopped,) = runs["alone"], runs["stopped"]
    assert_same_run(alone, stopped)
    assert torch.load(alone / "checkpoint.pt", weights_only=True)["rng"]["device"].numel() > 0
    again = subprocess.run([sys.executable, os.path.join(HERE, "hjbppo.py"), "--eval", str(alone), "--eval-episodes",
                            "3", "--seed", "3"], capture_output=True, text=True, check=False)  # the model, on the CPU
    assert again.returncode == 0 and json.loads((alone / "eval.json").read_text())["episodes"] == 3, again.stderr


def test_resume_is_deterministic_and_checks_flags(tmp_path, capsys):
    first = hjbppo.train(run_args(tmp_path / "a", "--total-timesteps", "256"))
    copy = tmp_path / "b"
    copy.mkdir()
    for f in ("checkpoint.pt", "progress.csv", "episodes.csv", "config.json"):
        (copy / f).write_bytes(Path(first, f).read_bytes())
    runs = [hjbppo.train(hjbppo.parse_args(["--resume", d, "--total-timesteps", "512"])) for d in (first, str(copy))]
    a, b = (progress_without_timing(d) for d in runs)
    assert a == b and [int(r["update"]) for r in a] == [1, 2, 3, 4]
    assert json.loads(open_text(first, "config.json"))["args"]["total_timesteps"] == 512
    sa, sb = (torch.load(os.path.join(d, "model.pt"), weights_only=True)["agent"] for d in runs)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    with pytest.raises(SystemExit) as exc:
        hjbppo.parse_args(["--resume", first, "--gamma", "0.5"])
    assert exc.value.code == 2 and "contradicts" in capsys.readouterr().err


def test_resume_refuses_in_one_line_what_it_cannot_continue(tmp_path, capsys):
    def refused(*argv):
        with pytest.raises(SystemExit) as exc:
            hjbppo.train(hjbppo.parse_args(list(argv)))
        errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hjbppo.py: error:")]
        assert exc.value.code == 2 and len(errors) == 1, errors
        return errors[0]
    run = hjbppo.train(run_args(tmp_path, "--total-timesteps", "512", "--run-name", "r"))  # 4 updates, finished
    finished = "has trained 512 steps; pass more --total-timesteps, or --eval it"
    assert finished in refused("--resume", run)
    assert finished in refused("--resume", run, "--total-timesteps", "256")
    os.remove(os.path.join(run, "eval.json"))  # as if killed after its last checkpoint
    assert finished in refused("--resume", run, "--total-timesteps", "256")
    ckpt = torch.load(os.path.join(run, "checkpoint.pt"), weights_only=True)
    other = "is not a checkpoint of this program and version"
    torch.save({k: v for k, v in ckpt.items() if k != "columns"}, os.path.join(run, "checkpoint.pt"))  # an earlier one
    assert other in refused("--resume", run)
    torch.save({**ckpt, "columns": ckpt["columns"][:5]}, os.path.join(run, "checkpoint.pt"))  # another program's
    assert other in refused("--resume", run)
    assert "config.json (FileNotFoundError" in refused("--resume", str(tmp_path))  # not a run directory
    assert not os.path.exists(os.path.join(run, "eval.json")) and len(read_csv(os.path.join(run, "progress.csv"))) == 4


def test_eval_is_repeatable_and_rejects_bad_files(tmp_path, capsys):
    run_dir = hjbppo.train(run_args(tmp_path, "--total-timesteps", "128"))
    results = [hjbppo.evaluate_saved(hjbppo.parse_args(["--eval", run_dir, "--eval-episodes", "3"]))
               for _ in range(2)]
    assert results[0] == results[1] and results[0]["episodes"] == 3
    saved = json.loads(open_text(run_dir, "eval.json"))
    assert saved["mean"] == pytest.approx(np.mean(saved["returns"])) and len(saved["returns"]) == 3
    # an independent rollout of u(x) = mu(x) gives the same first return
    model = torch.load(os.path.join(run_dir, "model.pt"), weights_only=True)
    agent = hjbppo.Agent(11, 2)
    agent.load_state_dict(model["agent"])
    env = gym.make("Reacher-v4")
    obs, _ = env.reset(seed=1)
    total, done = 0.0, False
    while not done:
        with torch.no_grad():
            action = agent.actor_mean(torch.tensor(obs, dtype=torch.float32)).numpy()
        obs, r, term, trunc, _ = env.step(np.clip(action, -1, 1))
        total, done = total + r, term or trunc
    assert saved["returns"][0] == pytest.approx(total)

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(Path(run_dir, "model.pt").read_bytes()[:200])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    for bad in (corrupt, foreign):
        for flag in ("--eval", "--resume"):
            with pytest.raises(SystemExit) as exc:
                argv = [flag, str(bad)]
                args = hjbppo.parse_args(argv)
                hjbppo.evaluate_saved(args)
            assert exc.value.code == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("hjbppo.py: error:"), err
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before


# ----------------------------------------------------------------------------- end to end against Stable-Baselines3
def sb3_linears(policy):
    """SB3's Linear layers, in the order of the Linear layers of hjbppo's actor_mean and critic."""
    return {"actor_mean": [*policy.mlp_extractor.policy_net[::2], policy.action_net],
            "critic": [*policy.mlp_extractor.value_net[::2], policy.value_net]}


def test_one_iteration_equals_stable_baselines3_ppo(monkeypatch):
    """--lambda-hjb 0 is SB3's PPO: one whole iteration (a 2048-step HalfCheetah rollout crossing two truncations,
    GAE, the 10-epoch update) of each, from the same weights, env seed, Gaussian noise and minibatch order."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.env_util import make_vec_env

    seed, T = 3, 2048
    args = hjbppo.parse_args(["--env-id", "HalfCheetah-v4", "--lambda-hjb", "0", "--seed", str(seed)])
    model = PPO("MlpPolicy", make_vec_env("HalfCheetah-v4", n_envs=1, seed=seed), seed=seed, device="cpu")
    policy = model.policy
    envs = hjbppo.make_envs(args)
    args.dt = 0.05
    agent = hjbppo.Agent(17, 6)
    with torch.no_grad():  # SB3's initial weights into hjbppo's agent
        for name, theirs in sb3_linears(policy).items():
            for layer, source in zip(getattr(agent, name)[::2], theirs, strict=True):
                layer.weight.copy_(source.weight)
                layer.bias.copy_(source.bias)
        agent.actor_logstd.copy_(policy.log_std)
    initial = {k: v.clone() for k, v in agent.state_dict().items()}
    optimizer = hjbppo.make_optimizer(agent, args)
    g = torch.Generator().manual_seed(11)
    eps = torch.randn((T, 1, 6), generator=g)
    perms = [torch.randperm(T, generator=g) for _ in range(args.update_epochs)]

    # SB3, with the noise injected into its Gaussian and the minibatch order into its buffer
    rows = iter(eps[:, 0])
    monkeypatch.setattr(DiagGaussianDistribution, "sample",
                        lambda self: self.distribution.loc + next(rows) * self.distribution.scale)
    _, callback = model._setup_learn(T, callback=None)
    callback.on_training_start(locals(), globals())
    model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=T)
    buf = model.rollout_buffer
    sb3 = {k: getattr(buf, k)[:, 0].copy() for k in ("observations", "actions", "rewards", "values", "log_probs",
                                                      "advantages", "returns", "episode_starts")}
    order = iter(perms)
    monkeypatch.setattr(np.random, "permutation", lambda n: next(order).numpy())
    model.train()

    # hjbppo, the same iteration through its own functions. Its rollout acts with a numpy copy of the actor, whose
    # float32 rounding differs from torch's by ~1e-8; MuJoCo's contacts amplify that to 1e-3 within 60 steps, so
    # here the rollout acts with the torch actor (SB3's arithmetic) and the numpy copy is checked against it below.
    fast_mean = hjbppo.numpy_policy_mean
    monkeypatch.setattr(hjbppo, "numpy_policy_mean", lambda a: lambda x: a.mean(torch.from_numpy(x)).detach().numpy())
    obs = hjbppo.reset_envs(envs, seed)
    rollout, _, episodes = hjbppo.collect_rollout(envs, agent, obs, eps)
    batch = hjbppo.compute_advantages(agent, rollout, args)
    with torch.no_grad():
        v_final = agent.value(torch.from_numpy(rollout["next_obs"][:, 0])).numpy()  # before the update changes V
    hjbppo.update_networks(agent, optimizer, batch, perms, args)

    trunc = rollout["truncations"][:, 0]
    assert trunc.sum() == 2 and not rollout["terminations"].any() and [e[0] for e in episodes] == [1000, 2000]
    np.testing.assert_array_equal(sb3["episode_starts"][1:], trunc[:-1])
    np.testing.assert_array_equal(rollout["actions"][:, 0], sb3["actions"])
    # hjbppo stores observations as float32, SB3 as float64; both networks see float32
    assert_close_in_ulps(rollout["obs"][:, 0], sb3["observations"], 1, "observations")  # one rounding to float32
    # SB3 folds the truncation bootstrap into the reward (R + gamma V(final obs)); hjbppo keeps it in GAE's delta
    bootstrap = np.where(trunc, args.gamma * v_final, 0.0)
    assert_close_in_ulps(rollout["rewards"][:, 0] + bootstrap, sb3["rewards"], 4, "rewards")  # float32 sums
    for ours, theirs in (("values", "values"), ("logprobs", "log_probs"), ("advantages", "advantages"),
                         ("returns", "returns")):
        assert_close_in_ulps(batch[ours], sb3[theirs], 32, ours)  # the networks' and GAE's float32 sums: ~2 ulps
    pairs = [(agent.actor_logstd, policy.log_std, initial["actor_logstd"])]
    for name, theirs in sb3_linears(policy).items():
        ours = getattr(agent, name)
        for i, (layer, source) in enumerate(zip(ours[::2], theirs)):
            pairs += [(layer.weight, source.weight, initial[f"{name}.{2 * i}.weight"]),
                      (layer.bias, source.bias, initial[f"{name}.{2 * i}.bias"])]
    for ours, theirs, before in pairs:  # the update moved every tensor, and both programs moved it alike
        assert (ours - before).abs().max() > 1e-4
        assert_close_in_ulps(ours, theirs, 32, "weights", scale=network_scale(agent.state_dict()))  # ~2 ulps
    assert_close_in_ulps(fast_mean(agent)(rollout["obs"][:, 0]), agent.mean(torch.from_numpy(
        rollout["obs"][:, 0])), 64, "numpy actor")  # the numpy actor: rounding apart, the same


def test_initial_networks_are_drawn_as_stable_baselines3_draws_them():
    """The equivalence tests copy one program's initial weights into the other; this checks that each draws them
    from the same distribution: orthogonal matrices (all singular values equal the gain, SB3's sqrt(2) / 0.01 / 1),
    zero biases, log sigma = 0, layer shapes alike."""
    from stable_baselines3 import PPO

    policy = PPO("MlpPolicy", "HalfCheetah-v4", seed=0, device="cpu").policy
    agent = hjbppo.Agent(17, 6)
    for name, theirs in sb3_linears(policy).items():
        ours, head_gain = getattr(agent, name), {"actor_mean": 0.01, "critic": 1.0}[name]
        for i, (layer, source) in enumerate(zip(ours[::2], theirs, strict=True)):
            gain = head_gain if i == 2 else math.sqrt(2)
            assert layer.weight.shape == source.weight.shape
            for w in (layer.weight, source.weight):
                torch.testing.assert_close(torch.linalg.svdvals(w.detach().double()),
                                           torch.full((min(w.shape),), gain, dtype=torch.float64), rtol=1e-5, atol=0)
            assert not layer.bias.any() and not source.bias.any()
    assert not agent.actor_logstd.any() and not policy.log_std.any()


def test_four_training_iterations_equal_stable_baselines3_learn(tmp_path, monkeypatch):
    """What one iteration cannot show: the state carried between iterations (Adam's moments, the episode running
    on across rollouts, the env's seeding, the rollout-end bootstrap). hjbppo's whole train() loop, numpy actor
    included, against SB3's learn() for 4 iterations of Reacher-v4 (smooth dynamics, so rounding stays small), fed
    the same initial weights, noise and minibatch orders. Resetting Adam or the envs each iteration moves the
    weights by > 0.1 and episode returns by > 1 here; the two programs agree to a few hundred float32 ulps."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.env_util import make_vec_env

    seed, iterations = 3, 4
    drawn = {"eps": [], "perms": []}
    collect, update, make_optimizer = hjbppo.collect_rollout, hjbppo.update_networks, hjbppo.make_optimizer
    monkeypatch.setattr(hjbppo, "collect_rollout", lambda envs, agent, obs, eps: (
        drawn["eps"].append(eps.clone()), collect(envs, agent, obs, eps))[1])
    monkeypatch.setattr(hjbppo, "update_networks", lambda agent, optimizer, batch, perms, args: (
        drawn["perms"].extend(perms), update(agent, optimizer, batch, perms, args))[1])
    monkeypatch.setattr(hjbppo, "make_optimizer", lambda agent, args: (
        drawn.update(initial={k: v.clone() for k, v in agent.state_dict().items()}), make_optimizer(agent, args))[1])
    run_dir = hjbppo.train(hjbppo.parse_args(["--env-id", "Reacher-v4", "--lambda-hjb", "0", "--seed", str(seed),
                                              "--total-timesteps", str(2048 * iterations), "--eval-episodes", "1",
                                              "--run-dir", str(tmp_path)]))
    model = PPO("MlpPolicy", make_vec_env("Reacher-v4", n_envs=1, seed=seed, monitor_dir=str(tmp_path / "sb3")),
                seed=seed, device="cpu")
    policy = model.policy
    pairs = [("actor_logstd", policy.log_std)] + [
        (f"{name}.{2 * i}.{kind}", getattr(layer, kind)) for name, layers in sb3_linears(policy).items()
        for i, layer in enumerate(layers) for kind in ("weight", "bias")]
    with torch.no_grad():
        for key, theirs in pairs:
            theirs.copy_(drawn["initial"][key])
    rows, order = iter(torch.cat(drawn["eps"])[:, 0]), iter(drawn["perms"])
    monkeypatch.setattr(DiagGaussianDistribution, "sample",
                        lambda self: self.distribution.loc + next(rows) * self.distribution.scale)
    monkeypatch.setattr(np.random, "permutation", lambda n: next(order).numpy())
    model.learn(2048 * iterations)

    ours = [float(r["episodic_return"]) for r in read_csv(os.path.join(run_dir, "episodes.csv"))]
    with open(tmp_path / "sb3" / "0.monitor.csv") as f:
        f.readline()  # the Monitor's JSON header
        theirs = [float(r["r"]) for r in csv.DictReader(f)]
    assert len(ours) == len(theirs) == 2048 * iterations // 50
    # 4 iterations: rounding differences feed back through the actions (here ~60 ulps of the returns' scale and
    # ~300 of the weights'); resetting Adam or the envs moves them by 10^4-10^6 ulps
    assert_close_in_ulps(ours, theirs, 1000, "episode returns")
    final = torch.load(os.path.join(run_dir, "model.pt"), weights_only=True)["agent"]
    for key, theirs in pairs:
        assert (final[key] - drawn["initial"][key]).abs().max() > 1e-3, key
        assert_close_in_ulps(final[key], theirs, 4000, key, scale=network_scale(final))


# ----------------------------------------------------------------------------- videos, W&B, v5
def test_capture_video_records_every_evaluation_episode_named_by_its_seed(tmp_path, recwarn):
    import imageio

    run_dir = hjbppo.train(run_args(tmp_path, "--total-timesteps", "128", "--eval-episodes", "2", "--capture-video"))
    hjbppo.evaluate_saved(hjbppo.parse_args(["--eval", run_dir, "--eval-episodes", "1", "--seed", "7",
                                             "--capture-video"]))  # beside the training's videos, none overwritten
    frames_per_episode = gym.make("Reacher-v4").spec.max_episode_steps + 1  # the reset frame, then one per step
    files = sorted(os.listdir(os.path.join(run_dir, "videos")))
    assert files == ["eval-seed1-episode-0.mp4", "eval-seed1-episode-1.mp4", "eval-seed7-episode-0.mp4"]
    assert not [w for w in recwarn if "Overwriting" in str(w.message)]  # RecordVideo's note on a folder in use
    first = {}
    for name in files:
        with imageio.get_reader(os.path.join(run_dir, "videos", name), "ffmpeg") as reader:
            frames = [frame for frame in reader]  # iterated: list() would trust the reader's infinite length hint
        assert len(frames) == frames_per_episode and frames[0].ndim == 3
        assert len({f.tobytes() for f in frames}) > frames_per_episode // 2  # the arm moves
        first[name] = frames[0].tobytes()
    assert len(set(first.values())) == 3  # each episode starts elsewhere: seed 7's is not seed 1's first


def test_v5_ids_take_the_v4_tasks_lambda_and_config_says_which(tmp_path):
    for v4 in hjbppo.PAPER_LAMBDA_HJB:
        assert hjbppo.parse_args(["--env-id", v4.replace("-v4", "-v5")]).lambda_hjb == hjbppo.PAPER_LAMBDA_HJB[v4]
    run_dir = hjbppo.train(run_args(tmp_path, "--env-id", "Reacher-v5", "--total-timesteps", "128"))
    config = json.loads(open_text(run_dir, "config.json"))
    assert (config["args"]["env_id"], config["env_version"], config["lambda_hjb"]) == ("Reacher-v5", "v5", 1.0)

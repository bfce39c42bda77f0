"""The HJB term's research variants (benchmarks/hjb_variants.py) against the simulator itself."""
import copy
import json
import os
import signal
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)
import batched  # noqa: E402
import hjb_variants  # noqa: E402
import hjbppo  # noqa: E402
import lqr  # noqa: E402
from test_batched import assert_logs_close, read_csv, run  # noqa: E402
from test_hjbppo import assert_close_in_ulps  # noqa: E402

pytestmark = [pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning"),
              pytest.mark.filterwarnings("ignore:.*Overriding environment LinearQuadratic-v0")]  # lqr, benchmarks.lqr


def observe(env_id, model, data):
    """The task's observation as a function of the state (qpos, qvel), kinematics recomputed from it."""
    mujoco.mj_kinematics(model, data)
    if env_id == "Reacher-v4":
        tip, target = (data.xpos[model.body(b).id] for b in ("fingertip", "target"))
        theta = data.qpos[:2]
        return np.concatenate([np.cos(theta), np.sin(theta), data.qpos[2:], data.qvel[:2], tip - target])
    clip = hjb_variants.VELOCITY_CLIP.get(env_id, np.inf)
    return np.concatenate([data.qpos[1:], np.clip(data.qvel, -clip, clip)])


def free_state(env_id, env, rng):
    """A state with no contact, no joint at a limit and no velocity at its clip: the body lifted clear of the floor,
    each limited joint inside the middle half of its range, velocities well inside the clip."""
    model, data = env.unwrapped.model, env.unwrapped.data
    qpos = env.unwrapped.init_qpos + rng.uniform(-0.3, 0.3, model.nq)
    if env_id != "Reacher-v4":
        qpos[1] += 2.0  # rootz: in the air
    for j in np.flatnonzero(model.jnt_limited):
        lo, hi = model.jnt_range[j]
        qpos[model.jnt_qposadr[j]] = rng.uniform(lo + (hi - lo) / 4, hi - (hi - lo) / 4)
    env.unwrapped.set_state(qpos, rng.uniform(-3, 3, model.nv))
    mujoco.mj_forward(model, data)
    assert data.ncon == 0 and all(data.efc_type != mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)
    return qpos


@pytest.mark.parametrize("env_id", ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Reacher-v4"])
def test_the_simulators_drift_is_a_tiny_step_of_the_simulator_through_the_observation(env_id):
    """On free states f(x, u) equals (obs(x after one MuJoCo step of 1e-6 s) - obs(x)) / 1e-6, the same control,
    the task's own integrator; and computing it leaves the env's data (its warm start too) as it was."""
    rng = np.random.default_rng(0)
    env = gym.make(env_id)
    env.reset(seed=0)
    scratch = hjb_variants.scratch_data(env)
    tiny = copy.copy(env.unwrapped.model)
    tiny.opt.timestep = 1e-6
    for _ in range(5):
        free_state(env_id, env, rng)
        action = rng.uniform(-1.5, 1.5, env.action_space.shape)  # beyond the range at times: clipped, as the env's
        before = {k: getattr(env.unwrapped.data, k).copy() for k in ("qpos", "qvel", "qacc_warmstart", "ctrl")}
        f = hjb_variants.drift(env_id, env, scratch, action)
        assert all(np.array_equal(getattr(env.unwrapped.data, k), v) for k, v in before.items())
        probe = mujoco.MjData(tiny)
        probe.qpos[:], probe.qvel[:] = env.unwrapped.data.qpos, env.unwrapped.data.qvel
        probe.ctrl[:] = np.clip(action, env.action_space.low, env.action_space.high)
        x0 = observe(env_id, tiny, probe)
        mujoco.mj_step(tiny, probe)
        fd = (observe(env_id, tiny, probe) - x0) / 1e-6
        np.testing.assert_allclose(f, fd, rtol=0, atol=1e-4 * np.abs(fd).max())  # O(1e-6 s) apart: RK4 ~5e-7
        assert f.shape == env.observation_space.shape


def test_a_clipped_velocity_has_no_derivative_and_other_envs_are_refused():
    env = gym.make("Hopper-v4")
    env.reset(seed=0)
    scratch = hjb_variants.scratch_data(env)
    qvel = np.zeros(env.unwrapped.model.nv)
    qvel[3] = 12.0  # past Hopper's clip of 10
    env.unwrapped.set_state(env.unwrapped.init_qpos, qvel)
    f = hjb_variants.drift("Hopper-v4", env, scratch, np.zeros(3))
    assert f[5 + 3] == 0.0 and f[5 + 2] != 0.0  # obs: qpos[1:] (5), then qvel; gravity moves the others
    with pytest.raises(hjb_variants.UnsupportedEnv, match="not Ant-v4"):
        hjb_variants.drift("Ant-v4", gym.make("Ant-v4"), None, np.zeros(8))


def test_the_lqrs_drift_is_a_x_plus_b_u():
    env = gym.make("benchmarks.lqr:LinearQuadratic-v0")
    env.reset(seed=3)
    u = np.array([5.0])  # beyond U_MAX: clipped
    want = lqr.A @ env.unwrapped.x + lqr.B @ np.clip(u, -lqr.U_MAX, lqr.U_MAX)
    assert np.array_equal(hjb_variants.drift("benchmarks.lqr:LinearQuadratic-v0", env, None, u), want)


def hopper_at(env, clearance, vz):
    """Hopper at rest but for a vertical velocity vz, each joint in the middle of its range (at no limit), its lowest
    point `clearance` above the floor (found by bisection on the contact test)."""
    model, data = env.unwrapped.model, env.unwrapped.data
    qpos, qvel = env.unwrapped.init_qpos.copy(), np.zeros(model.nv)
    for j in np.flatnonzero(model.jnt_limited):
        qpos[model.jnt_qposadr[j]] = model.jnt_range[j].mean()
    touching, clear = -2.0, 2.0  # root height offsets
    for _ in range(40):
        env.unwrapped.set_state(qpos + np.eye(model.nq)[1] * (touching + clear) / 2, qvel)
        mujoco.mj_forward(model, data)
        touching, clear = ((touching + clear) / 2, clear) if data.ncon else (touching, (touching + clear) / 2)
    qvel[1] = vz
    env.unwrapped.set_state(qpos + np.eye(model.nq)[1] * (clear + clearance), qvel)
    mujoco.mj_forward(model, data)


def test_smooth_steps_exclude_a_step_onto_the_floor_and_keep_free_flight():
    """The rule on hand-made Hopper states, its joints at no limit: falling from 1 cm above the floor at 3 m/s it
    lands within the step (excluded); 1 m up nothing touches (kept), unless a velocity passes its clip, or a joint
    sits at its limit; the replay is the env's own step bit for bit."""
    env = gym.make("Hopper-v4")
    env.reset(seed=0)
    scratch = hjb_variants.scratch_data(env)
    action = np.zeros(3)
    for clearance, vz, kept in ((0.01, -3.0, False), (1.0, 0.0, True)):
        hopper_at(env, clearance, vz)
        smooth, replayed = hjb_variants.step_is_smooth("Hopper-v4", env, scratch, action)
        touching_before = hjb_variants.contact_pairs(env.unwrapped.data)
        env.step(action)
        assert smooth == kept and np.array_equal(replayed, env.unwrapped.data.qpos)
        mujoco.mj_forward(env.unwrapped.model, env.unwrapped.data)  # the contacts of the state the step ends in
        assert bool(hjb_variants.contact_pairs(env.unwrapped.data)) != kept and not touching_before  # the landing
    hopper_at(env, 1.0, 0.0)
    assert hjb_variants.step_is_smooth("Hopper-v4", env, scratch, action)[0]
    qvel = env.unwrapped.data.qvel.copy()
    qvel[3] = 11.0  # past the observation's clip
    env.unwrapped.set_state(env.unwrapped.data.qpos.copy(), qvel)
    assert not hjb_variants.step_is_smooth("Hopper-v4", env, scratch, action)[0]
    hopper_at(env, 1.0, 0.0)
    qpos = env.unwrapped.data.qpos.copy()
    qpos[3] = 0.01  # the thigh joint just past the top of its range [-150 deg, 0]: the limit acts
    env.unwrapped.set_state(qpos, np.zeros(env.unwrapped.model.nv))
    assert not hjb_variants.step_is_smooth("Hopper-v4", env, scratch, action)[0]


def test_every_lqr_step_is_smooth():
    env = gym.make("benchmarks.lqr:LinearQuadratic-v0")
    env.reset(seed=1)
    assert all(hjb_variants.step_is_smooth("benchmarks.lqr:LinearQuadratic-v0", env, None, np.array([u]))[0]
               for u in np.linspace(-10, 10, 9))


def test_two_sample_mse_f_is_the_squared_mean_residual_and_one_sample_adds_its_variance():
    """On the LQR with a fixed quadratic critic V(x) = -x'Px the residual of eq. (6) (hjbppo.hjb_residual, autograd's
    grad_x V, both forms) is a quadratic a + b z + c z^2 in the action's noise z, u = mu + sigma z; so E res = a + c
    and Var res = b^2 + 2 c^2 exactly. Over 400,000 draws, mean(res res') matches (E res)^2 and mean(res^2)
    (E res)^2 + Var res, within 5 standard errors."""
    p = np.array([[2.0, 0.3], [0.3, 1.0]])
    x, mu, sigma, gamma = np.array([0.7, -0.4]), -0.8, 0.6, 0.99
    ad, bd = lqr.zoh()
    n = 400_000
    rng = np.random.default_rng(0)

    def residuals(z, form):
        u = mu + sigma * z
        obs = torch.tensor(np.tile(x, (len(z), 1)), requires_grad=True)
        value = -((obs @ torch.tensor(p)) * obs).sum(-1)
        next_obs = torch.tensor(x @ ad.T + np.outer(u, bd[:, 0]))
        reward = torch.tensor(-(x @ lqr.Q @ x + lqr.R[0, 0] * u ** 2) * lqr.DT)
        return hjbppo.hjb_residual(value, obs, next_obs, reward, gamma, lqr.DT)[form].detach().numpy()

    for form in ("paper", "consistent"):
        r0, r1, r2 = residuals(np.array([-1.0, 0.0, 1.0]), form)  # the quadratic's coefficients, from three points
        a, b, c = r1, (r2 - r0) / 2, (r2 + r0) / 2 - r1
        mean, var = a + c, b ** 2 + 2 * c ** 2
        res, res_second = residuals(rng.standard_normal(n), form), residuals(rng.standard_normal(n), form)
        two, one = res * res_second, res ** 2
        assert abs(hjb_variants.two_sample_mse_f(res, res_second) - mean ** 2) < 5 * two.std() / np.sqrt(n)
        assert abs(one.mean() - (mean ** 2 + var)) < 5 * one.std() / np.sqrt(n)
        assert var > 0.1 * mean ** 2  # the variance term is not negligible here: the two estimates differ


def test_action_sensitivity_is_the_spread_of_the_critic_over_next_states_of_sampled_actions():
    """The LQR, a linear policy u = -k x + sigma z and a quadratic critic V(x) = -x'Px: V(x') with x' = Ad x + Bd u is
    a quadratic a + b z + c z^2 in the noise, so its standard deviation at a state is sqrt(b^2 + 2c^2) exactly. Over
    20,000 actions a state the measured spread matches it (2%), the states are the policy's own (every 10th of its
    rollout, in order), and a critic twice as steep is exactly twice as sensitive on the same samples."""
    env_id = "benchmarks.lqr:LinearQuadratic-v0"

    class Linear:  # the policy: mean -k x, log sigma
        actor_logstd = torch.tensor([np.log(0.5)])

        def mean(self, x):
            return -(x @ torch.tensor([[0.8], [0.3]], dtype=x.dtype))

    agent, p = Linear(), np.array([[2.0, 0.3], [0.3, 1.0]])
    envs, saved = hjb_variants.policy_states(env_id, agent, states=4, every=10, seed=2)
    assert len(saved) == 4 and not saved[0]["unsaved"]
    ad, bd = lqr.zoh()

    def value(x):
        return -np.einsum("ni,ij,nj->n", x.astype(np.float64), p, x.astype(np.float64))
    got = hjb_variants.action_sensitivity(envs, saved, agent, {"V": value, "2V": lambda x: 2 * value(x)},
                                          actions=20_000, seed=0)
    spreads = []
    for state in saved:
        x = state["obs"][0]
        mu, sigma = float(-(x @ np.array([0.8, 0.3]))), 0.5
        base = ad @ x + bd[:, 0] * mu  # x' = base + d z
        d = bd[:, 0] * sigma
        b, c = -2 * base @ p @ d, -d @ p @ d  # V(x') = -base'P base + b z + c z^2
        spreads.append(np.sqrt(b ** 2 + 2 * c ** 2))
    assert got["V"] == pytest.approx(np.mean(spreads), rel=0.02) and got["2V"] == pytest.approx(2 * got["V"], rel=1e-12)
    rollout = hjb_variants.policy_states(env_id, agent, states=4, every=10, seed=2)[1]
    assert all(np.array_equal(s["obs"], r["obs"]) for s, r in zip(saved, rollout))  # the same states, seeded


# ----------------------------------------------------------------------------- the variants in the engine
LQR = "benchmarks.lqr:LinearQuadratic-v0"


def stacked_agent(env_id, seeds):
    first = hjbppo.make_env(env_id)
    torch.manual_seed(0)
    return batched.StackedAgent([hjbppo.Agent(first.observation_space.shape[0], first.action_space.shape[0])
                                 for _ in seeds]), first.action_space.shape[0]


def rollout(env_id, variant, eps, seeds=(1, 2)):
    """batched.collect_rollouts under the variant; two-sample's second actions get the main actions' noise."""
    agent, _ = stacked_agent(env_id, seeds)
    envs = [hjbppo.make_envs(hjbppo.parse_args(["--env-id", env_id, "--lambda-hjb", "0"])) for _ in seeds]
    obs = np.stack([hjbppo.reset_envs(e, s) for e, s in zip(envs, seeds)])
    spec = variant and hjb_variants.engine_state(variant, env_id, envs, seeds)
    if variant == "two-sample":
        spec["noise2"] = (agent.actor_logstd.exp()[:, None, None] * eps).detach().numpy()
    return batched.collect_rollouts(envs, agent, obs, eps, variant=spec)


@pytest.mark.parametrize("env_id", ["Hopper-v4", LQR])
def test_a_variants_rollout_is_the_default_one_and_the_twin_repeats_the_envs_own_step(env_id):
    """Each variant records beside the rollout and leaves it as it is: the same actions, observations, rewards and
    episode ends, bit for bit. Two-sample's twin, given the main action's noise as its second action's, steps from
    the copied state exactly as the env did (warm start included): next_obs2 = next_obs, rewards2 = rewards."""
    _, act_dim = stacked_agent(env_id, (1, 2))
    eps = torch.randn((2, 300, 1, act_dim), generator=torch.Generator().manual_seed(5))
    default, obs, episodes = rollout(env_id, None, eps)
    assert sum(map(len, episodes)) > 0  # the steps cross an episode's end (Hopper falls; the LQR truncates at 200)
    for variant in hjb_variants.VARIANTS:
        ours, ours_obs, ours_episodes = rollout(env_id, variant, eps)
        assert ours_episodes == episodes and np.array_equal(ours_obs, obs)
        for k, v in default.items():
            assert np.array_equal(ours[k], v), (variant, k)
        if variant == "two-sample":
            assert np.array_equal(ours["next_obs2"], default["next_obs"])
            assert np.array_equal(ours["rewards2"], default["rewards"])
        if variant == "smooth-steps":
            kept = ours["smooth"].mean()
            assert kept == 1.0 if env_id == LQR else 0.0 < kept < 1.0  # Hopper: its contacts begin and end


def minibatch(env_id, n=64, seed=0):
    """A hand-made minibatch [1, n, ...] of the env's own transitions under random actions."""
    env, rng = hjbppo.make_env(env_id), np.random.default_rng(seed)
    obs, rows = env.reset(seed=seed)[0], []
    for _ in range(n):
        action = rng.uniform(env.action_space.low, env.action_space.high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, next_obs, action, reward))
        obs = env.reset()[0] if terminated or truncated else next_obs
    o, o2, a, r = (torch.tensor(np.array(c), dtype=torch.float32)[None] for c in zip(*rows))
    return {"obs": o, "next_obs": o2, "actions": a, "rewards": r, "logprobs": torch.zeros(1, n),
            "advantages": torch.randn(1, n, generator=torch.Generator().manual_seed(seed)), "returns": r * 10}


def loss_and_grads(loss_fn, mb, args, env_id):
    agent, _ = stacked_agent(env_id, (1,))
    loss, parts, _ = loss_fn(agent, mb, args)
    grads = torch.autograd.grad(loss.sum(), list(agent.parameters()))
    return parts, dict(zip([n for n, _ in agent.named_parameters()], grads))


@pytest.mark.parametrize("env_id", ["Hopper-v4", LQR])
def test_a_variant_at_its_reduction_is_the_default_loss_and_gradient(env_id):
    """Each variant's MSE_f where it must equal the finite difference's: simulator-drift given f = (x' - x) / dt,
    two-sample given res' = res (its second step the first), smooth-steps with every step kept. Its value and
    every parameter's gradient equal hjbppo.minibatch_loss's (consistent form, the same lambda), to float32
    rounding; smooth-steps on half the steps is the mean of hjbppo.hjb_residual's squares over that half."""
    args = hjbppo.parse_args(["--env-id", env_id, "--hjb-form", "consistent", "--lambda-hjb", "0.5"])
    args.dt = hjbppo.make_env(env_id).unwrapped.dt
    mb = minibatch(env_id)
    n = mb["obs"].shape[1]
    want, want_grads = loss_and_grads(hjbppo.minibatch_loss, mb, args, env_id)
    reductions = {"simulator-drift": {"drift": (mb["next_obs"] - mb["obs"]) / args.dt},
                  "two-sample": {"next_obs2": mb["next_obs"], "rewards2": mb["rewards"]},
                  "smooth-steps": {"smooth": torch.ones(1, n)}}
    for variant, extra in reductions.items():
        args.hjb_variant = variant
        got, grads = loss_and_grads(hjb_variants.minibatch_loss, {**mb, **extra}, args, env_id)
        assert got.keys() == want.keys()
        for k in want:
            assert_close_in_ulps(got[k], want[k], 8, f"{variant} {k}")
        scale = max(g.abs().max() for g in want_grads.values())
        for name, g in want_grads.items():
            assert_close_in_ulps(grads[name], g, 64, f"{variant} d/d{name}", scale=scale)
    args.hjb_variant = "smooth-steps"
    kept = torch.arange(n) % 2 == 0
    got, _ = loss_and_grads(hjb_variants.minibatch_loss, {**mb, "smooth": kept[None].float()}, args, env_id)
    agent, _ = stacked_agent(env_id, (1,))
    x = mb["obs"][:, kept].requires_grad_(True)
    res = hjbppo.hjb_residual(agent.value(x), x, mb["next_obs"][:, kept], mb["rewards"][:, kept], args.gamma,
                              args.dt)["consistent"]
    assert_close_in_ulps(got["mse_f"], res.pow(2).mean(-1).detach(), 8, "smooth-steps on half")
    assert_close_in_ulps(got["mse_f_consistent"], want["mse_f_consistent"], 8, "the logged single-sample MSE_f")


VARIANT_RUN = ["--env-id", "Hopper-v4", "--hjb-form", "consistent", "--clip-grad", "apart", "--num-steps", "256",
               "--minibatch-size", "64", "--eval-episodes", "1"]


@pytest.mark.parametrize("variant", hjb_variants.VARIANTS)
def test_a_variants_batch_equals_a_seed_trained_alone(tmp_path, variant):
    """Whole processes, two updates: seed 3 in a batch with seed 1 and alone logs the same rows (the variant's
    mechanism column too) to float32 rounding, the first rollout's episodes bit for bit; config.json records the
    variant."""
    argv = [*VARIANT_RUN, "--hjb-variant", variant, "--total-timesteps", "512"]
    batch = run(os.path.join(HERE, "batched.py"), "--seeds", "1", "3", "--run-dir", str(tmp_path / "batch"), *argv)
    assert batch.returncode == 0, batch.stderr
    seed = "3"
    alone = run(os.path.join(HERE, "batched.py"), "--seeds", seed, "--run-dir", str(tmp_path / seed), *argv)
    assert alone.returncode == 0, alone.stderr
    ours, theirs = (read_csv(d / f"seed{seed}" / "progress.csv") for d in (tmp_path / "batch", tmp_path / seed))
    assert hjb_variants.COLUMNS[variant][0] in ours[0]
    assert_logs_close(ours, theirs, rtol=1e-3)
    ep_ours, ep_theirs = (read_csv(d / f"seed{seed}" / "episodes.csv")
                          for d in (tmp_path / "batch", tmp_path / seed))
    first = [e for e in ep_theirs if int(e["global_step"]) <= 256]
    assert ep_ours[:len(first)] == first  # the first rollout bit for bit; then the batch's kernels round apart
    assert_logs_close(ep_ours, ep_theirs, rtol=1e-3)
    config = json.loads((tmp_path / "batch" / f"seed{seed}" / "config.json").read_text())
    assert config["args"]["hjb_variant"] == variant


def test_a_killed_two_sample_batch_resumes_exactly_and_a_resume_without_the_variant_is_refused(tmp_path):
    """SIGKILL after update 3 of 6 (checkpoints every update), then the same command: every row but the timing
    equals the uninterrupted run's exactly, the second actions' generators restored with the rest."""
    argv = [*VARIANT_RUN, "--hjb-variant", "two-sample", "--total-timesteps", "1536", "--checkpoint-every", "1"]
    straight = run(os.path.join(HERE, "batched.py"), "--seeds", "2", "--run-dir", str(tmp_path / "a"), *argv)
    assert straight.returncode == 0, straight.stderr
    cmd = [sys.executable, os.path.join(HERE, "batched.py"), "--seeds", "2", "--run-dir", str(tmp_path / "b"), *argv]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if line.startswith("update 4/"):
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    without = run(os.path.join(HERE, "batched.py"), "--seeds", "2", "--run-dir", str(tmp_path / "b"),
                  *argv[:argv.index("--hjb-variant")], *argv[argv.index("--hjb-variant") + 2:])
    assert without.returncode == 2 and "--hjb-variant None contradicts the checkpoint's two-sample" in without.stderr
    resumed = run(*cmd[1:])
    assert resumed.returncode == 0 and "resuming" in resumed.stdout, resumed.stderr
    timing = {"sps", "rollout_s", "update_s"}
    a, b = (read_csv(d / "seed2" / "progress.csv") for d in (tmp_path / "a", tmp_path / "b"))
    assert [{k: v for k, v in r.items() if k not in timing} for r in b] == \
        [{k: v for k, v in r.items() if k not in timing} for r in a] and len(a) == 6


def test_the_variants_section_reports_rule_4_per_task_from_the_runs_scores(monkeypatch):
    """The mechanism (a run's mean over updates, then over seeds) and the action sensitivity relative to PPO's critic
    (the mean over seeds [min, max]), for each arm and for FD, from hand-made scores."""
    from analysis import rules, stats, variants
    monkeypatch.setattr(stats, "REPS", 50)

    def cell(**extra):
        return [{"seed": k, "final": float(k), "auc": float(k), **{n: f(k) for n, f in extra.items()}}
                for k in rules.VARIANT_SEEDS]
    apart = {("Hopper-v4", "hjbppo-consistent"): cell(sensitivity=lambda k: 0.1 * k), ("Hopper-v4", "ppo"): cell()}
    hjb = {("Hopper-v4", "two-sample"): cell(variance_share=lambda k: 0.5 + 0.01 * k, sensitivity=lambda k: 1.0 + k)}
    out = "\n".join(variants.variants_section(hjb, apart, []))
    assert "| two-sample | Hopper-v4 | share of the one-sample MSE_f that is variance | 0.555 |" in out  # 0.5 + 0.055
    assert "| Hopper-v4 | two-sample | 10 | 6.5 [2, 11] |" in out and "| Hopper-v4 | FD | 10 | 0.55 [0.1, 1] |" in out

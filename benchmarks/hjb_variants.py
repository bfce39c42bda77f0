"""Research variants of eq. (6)'s HJB term (not the paper's; hjbppo.py keeps eq. 6 as printed).

The simulator's drift: eq. (6) replaces Theorem 1's f(x, u) by the finite difference (x_{t+1} - x_t) / dt. Here f is
the simulator's own instantaneous d(obs)/dt at (x_t, u_t): MuJoCo's qacc from mj_forward with the control set, on a
scratch copy of the state (the env's own data, its solver warm start included, is left untouched, so the trajectory
is the default one bit for bit), then the chain rule through each task's observation as a function of the state
(Reacher-v4's env computes its fingertip term from the kinematics of the step's last substep but one). The control
is clipped to the action space, as the env's caller clips it (MuJoCo clamps it to ctrlrange too). Supported:
Hopper-v4, Walker2d-v4, HalfCheetah-v4, Reacher-v4 and the LQR (benchmarks.lqr); any other env is refused in one
line.

The three variants (batched.py --hjb-variant; rules in benchmarks/analysis/rules.py VARIANT_RULES), each on the
consistent form of eq. (6): simulator-drift (f as above), two-sample (mean(res * res') over a second action from a
generator of its own, stepped from a copy of the state: the main trajectory and its draws are the default's) and
smooth-steps (MSE_f over the steps where Theorem 1's assumptions hold). What each needs is recorded during the
rollout (before_step) beside next_obs; minibatch_loss swaps it into the loss.

    python benchmarks/hjb_variants.py [--results results]    # rule 4's action sensitivity of the finished runs
"""
import argparse
import json
import math
import os
import sys

import mujoco
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import hjbppo  # noqa: E402

VARIANTS = ("simulator-drift", "two-sample", "smooth-steps")
RECORDS = ("drift", "next_obs2", "rewards2", "smooth")  # what the variants record of each step, beside next_obs
COLUMNS = {"simulator-drift": ("drift_gap",), "two-sample": ("variance_share",), "smooth-steps": ("kept_fraction",)}
SECOND_SEED = 1_000_003  # two-sample: seed k's second actions come from a generator seeded k + SECOND_SEED
SUPPORTED = ("Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Reacher-v4", "benchmarks.lqr:LinearQuadratic-v0")
VELOCITY_CLIP = {"Hopper-v4": 10.0, "Walker2d-v4": 10.0}  # the observation's clip of qvel (0 derivative where clipped)


class UnsupportedEnv(ValueError):
    pass


def check_supported(env_id):
    """The env ids the variants are defined for (the drift's observation maps); a one-line error for any other."""
    if env_id not in SUPPORTED:
        raise UnsupportedEnv(f"the HJB term's variants are defined for {', '.join(SUPPORTED)}, not {env_id}")


def scratch_data(env):
    """A second MjData of the env's model, for evaluating f without touching the env's own."""
    return mujoco.MjData(env.unwrapped.model)


def load_scratch(env, scratch, action):
    """The env's current state (its solver warm start too) into scratch, with ctrl = the clipped action."""
    data = env.unwrapped.data
    scratch.qpos[:], scratch.qvel[:], scratch.act[:] = data.qpos, data.qvel, data.act
    scratch.qacc_warmstart[:], scratch.time = data.qacc_warmstart, data.time
    scratch.ctrl[:] = np.clip(action, env.action_space.low, env.action_space.high)


def qacc(env, scratch, action):
    """MuJoCo's instantaneous joint accelerations at the env's current state with ctrl = the clipped action."""
    load_scratch(env, scratch, action)
    mujoco.mj_forward(env.unwrapped.model, scratch)
    return scratch.qacc.copy()


def drift(env_id, env, scratch, action):
    """f(x, u) = d(obs)/dt at the env's current state and the action, through the task's observation map."""
    check_supported(env_id)
    base = env.unwrapped
    if env_id.startswith("benchmarks.lqr"):
        from lqr import A, B, U_MAX  # noqa: E402  (benchmarks/ is on the path where the LQR is)
        return A @ base.x + B @ np.clip(np.asarray(action, dtype=np.float64), -U_MAX, U_MAX)
    data, acc = base.data, qacc(env, scratch, action)
    if env_id == "Reacher-v4":  # [cos q, sin q, target xy, q', fingertip - target]
        theta, omega = data.qpos[:2], data.qvel[:2]
        jacs = []
        for body in ("fingertip", "target"):  # the bodies' frame velocities, from the current state's kinematics
            jac = np.zeros((3, base.model.nv))
            mujoco.mj_jacBody(base.model, scratch, jac, None, base.model.body(body).id)
            jacs.append(jac)
        return np.concatenate([-np.sin(theta) * omega, np.cos(theta) * omega, data.qvel[2:], acc[:2],
                               (jacs[0] - jacs[1]) @ data.qvel])
    clip = VELOCITY_CLIP.get(env_id)  # [qpos[1:], qvel (clipped)]
    dvel = acc if clip is None else np.where(np.abs(data.qvel) < clip, acc, 0.0)
    return np.concatenate([data.qvel[1:], dvel])


def contact_pairs(data):
    """The set of touching geom pairs in data's last forward pass."""
    return set(map(tuple, np.sort(data.contact.geom[:data.ncon], axis=1).tolist()))  # arrays: 20x a Python loop


def limit_active(data):
    return bool((data.efc_type[:data.nefc] == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT).any())


def step_is_smooth(env_id, env, scratch, action):
    """Smooth steps only: whether the step from the env's current state under `action` meets Theorem 1's
    assumptions, decided before the env takes it, on a replay of its substeps in `scratch` (the env's state and
    solver warm start copied, so the replay is the env's own step): no contact begins or ends within the step (the
    touching geom pairs are the same at every substep and at the end), no joint is at a limit, and no velocity is
    at its observation clip at either end. Every step of the LQR is smooth. Returns (smooth, the replayed qpos)."""
    check_supported(env_id)
    if env_id.startswith("benchmarks.lqr"):
        return True, None
    base = env.unwrapped
    model = base.model
    load_scratch(env, scratch, action)
    clip = VELOCITY_CLIP.get(env_id, np.inf)
    smooth, pairs = bool((np.abs(scratch.qvel) < clip).all()), []
    for _ in range(base.frame_skip):
        mujoco.mj_step(model, scratch)  # its forward pass: the contacts and limits at this substep's start
        pairs.append(contact_pairs(scratch))
        smooth &= not limit_active(scratch)
    mujoco.mj_forward(model, scratch)  # the end state's contacts and limits
    pairs.append(contact_pairs(scratch))
    smooth &= not limit_active(scratch) and all(p == pairs[0] for p in pairs)
    smooth &= bool((np.abs(scratch.qvel) < clip).all())
    return smooth, scratch.qpos.copy()


def two_sample_mse_f(res, res_second):
    """The two-sample residual's MSE_f: mean(res * res'), res and res' the residuals at one state of two independent
    actions u, u' ~ pi(.|x). Its expectation is (E_u res)^2, the squared residual of the policy's HJB equation, where
    mean(res^2) adds Var_u res; it can be negative on a minibatch (its gradient is what counts)."""
    return (res * res_second).mean(-1)


def sample_actions(agent, obs, n, generator, space):
    """n actions of the agent's Gaussian policy at obs [1, obs_dim], clipped to the action space (as the env gets
    them)."""
    with torch.no_grad():
        mean = agent.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        eps = torch.randn((n, mean.shape[-1]), generator=generator).numpy()
        return np.clip(mean + agent.actor_logstd.exp().numpy() * eps, space.low, space.high)


def policy_states(env_id, agent, states=100, every=10, seed=0):
    """Rule 4's states (rules.VARIANT_RULES): every `every`-th state of a rollout of the agent's own policy from
    `seed`, each as hjbppo's exact-resume state (envs_state), with the envs they belong to."""
    envs = {"envs": [hjbppo.make_env(env_id)], "returns": np.zeros(1), "lengths": np.zeros(1, dtype=int)}
    obs, generator, saved = hjbppo.reset_envs(envs, seed), torch.Generator().manual_seed(seed), []
    for t in range(states * every):
        if t % every == 0:
            saved.append(hjbppo.envs_state(envs, obs))
        obs = hjbppo.step_envs(envs, sample_actions(agent, obs, 1, generator, envs["envs"][0].action_space))[0]
    return envs, saved


def action_sensitivity(envs, saved, agent, critics, actions=32, seed=0):
    """Rule 4's action sensitivity: at each saved state, `actions` actions sampled from the agent's policy, each next
    state x' simulated from the saved state (restored exactly); per critic (name: a function of a float32 obs
    batch returning V), the standard deviation of V(x') over the actions, its mean over the states. Every critic
    sees the same next states, so their ratio compares the critics alone."""
    generator, spread = torch.Generator().manual_seed(seed), {name: [] for name in critics}
    for state in saved:
        next_obs = []
        for action in sample_actions(agent, state["obs"], actions, generator, envs["envs"][0].action_space):
            hjbppo.restore_envs(envs, state, seed)
            next_obs.append(hjbppo.step_envs(envs, action[None])[1][0])  # the real x', also at an episode's end
        for name, critic in critics.items():
            spread[name].append(float(np.std(critic(np.asarray(next_obs, dtype=np.float32)))))
    return {name: float(np.mean(v)) for name, v in spread.items()}


# ----------------------------------------------------------------------------- the variants in the engine
def check_args(variant, seed_args):
    """What --hjb-variant needs of hjbppo.py's flags (a ValueError with the one line to print otherwise); records the
    variant in each seed's args, so in its config.json and its batch's checkpoint, which a resume must match."""
    if not variant:
        return
    args = seed_args[0]
    try:
        check_supported(args.env_id)
    except UnsupportedEnv as e:
        raise ValueError(f"--hjb-variant {variant}: {e}; pick one of those --env-id's, or drop --hjb-variant") from None
    if args.hjb_form != "consistent":
        raise ValueError(f"--hjb-variant {variant} is a variant of the consistent form; add --hjb-form consistent")
    if not args.lambda_hjb:
        raise ValueError(f"--hjb-variant {variant} changes the HJB term, which --lambda-hjb 0 leaves out; give a "
                         "lambda > 0")
    for a in seed_args:
        a.hjb_variant = variant


def engine_state(variant, env_id, seed_envs, seeds):
    """What batched.py carries for the variant: per seed its envs' helpers and (two-sample) its second actions'
    generator, and the noise drawn from them for the rollout at hand."""
    return {"name": variant, "env_id": env_id, "helpers": [helpers(variant, env_id, e) for e in seed_envs],
            "generators": [torch.Generator().manual_seed(s + SECOND_SEED) for s in seeds] if variant == "two-sample"
            else [], "noise2": None}


def draw_second_actions(variant, log_std, shape):
    """Two-sample: each seed's second-action noise sigma eps' [K, T, N, A] for the next rollout, from its own stream
    (the main draws untouched)."""
    if variant["generators"]:
        eps2 = torch.stack([torch.randn(shape, generator=g) for g in variant["generators"]])
        variant["noise2"] = (log_std.detach().cpu().exp()[:, None, None] * eps2).numpy()


def record(variant, ro, t, k, envs, actions, mean):
    """Into the rollout ro ([T, K, ...] arrays), what the variant needs of step t of seed k's envs, before they take
    it under `actions` (clipped); mean: the policy's mean there, for the second action."""
    space = envs["envs"][0].action_space
    second = None if variant["noise2"] is None else np.clip(mean + variant["noise2"][k, t], space.low, space.high)
    for name, v in before_step(variant["name"], variant["env_id"], envs, variant["helpers"][k], actions,
                               second).items():
        ro.setdefault(name, np.zeros((len(ro["obs"]), len(ro["obs"][0]), *v.shape), np.float32))[t, k] = v


def helpers(variant, env_id, envs):
    """Per env what the variant's before_step needs: a scratch MjData (drift, smooth), or a twin env (two-sample)."""
    check_supported(env_id)
    if variant == "two-sample":
        return [hjbppo.make_env(env_id).unwrapped for _ in envs["envs"]]
    return [None if env_id.startswith("benchmarks.lqr") else scratch_data(env) for env in envs["envs"]]


def second_step(env, twin, action):
    """The next obs and reward of `action` from the env's current state, stepped in its twin (the env untouched)."""
    base = env.unwrapped
    if hasattr(base, "x"):  # the LQR: its state is x
        twin.x = base.x.copy()
    else:  # MuJoCo: the whole mjData (state, warm start, time), so the twin's step is the env's own under `action`
        mujoco.mj_copyData(twin.data, twin.model, base.data)
    obs, reward = twin.step(action)[:2]
    return obs, reward


def before_step(variant, env_id, envs, helper, actions, second_actions=None):
    """What the variant records for the step each env is about to take under `actions` (clipped, as it gets them):
    {"drift": f [N, D]}, {"next_obs2": [N, D], "rewards2": [N]} or {"smooth": [N]}."""
    pairs = list(zip(envs["envs"], helper, actions))
    if variant == "simulator-drift":
        return {"drift": np.stack([drift(env_id, env, scratch, a) for env, scratch, a in pairs])}
    if variant == "smooth-steps":
        return {"smooth": np.array([step_is_smooth(env_id, env, scratch, a)[0] for env, scratch, a in pairs])}
    steps = [second_step(env, twin, a) for (env, twin, _), a in zip(pairs, second_actions)]
    return {"next_obs2": np.stack([o for o, _ in steps]), "rewards2": np.array([r for _, r in steps])}


def columns(variant, rollout, k, losses, dt):
    """Rule 4's per-update quantity of seed k (its progress.csv column): from its rollout ([T, K, N, ...] arrays) or,
    two-sample's, its losses; none without a variant."""
    if not variant:
        return {}
    if variant["name"] == "two-sample":  # the share of the single-sample MSE_f that is variance
        return {"variance_share": 1.0 - losses["mse_f"] / losses["mse_f_consistent"]}
    ro = {n: v[:, k] for n, v in rollout.items()}
    if variant["name"] == "simulator-drift":  # |f_simulator - f_difference| / |f_simulator|, the median transition's
        f = ro["drift"].astype(np.float64)
        difference = (ro["next_obs"].astype(np.float64) - ro["obs"]) / dt
        return {"drift_gap": float(np.median(np.linalg.norm(f - difference, axis=-1) / np.linalg.norm(f, axis=-1)))}
    return {"kept_fraction": float(ro["smooth"].mean())}


def residual(value, grad_v, f, rewards, gamma, dt):
    """hjbppo.hjb_residual's consistent form with the drift f given: V ln(gamma) / dt + R / dt + grad_x V . f."""
    return (value * math.log(gamma) + rewards) / dt + (grad_v * f).sum(-1)


def minibatch_loss(agent, mb, args):
    """hjbppo.minibatch_loss with the variant's MSE_f in eq. (6)'s place (consistent form). The logged mse_f_paper and
    mse_f_consistent stay the finite difference's single-sample ones; mse_f is the variant's, the one trained."""
    loss, parts, new_logprob = hjbppo.minibatch_loss(agent, mb, argparse.Namespace(**{**vars(args), "lambda_hjb": 0}))
    x = mb["obs"].detach().requires_grad_(True)
    value = agent.value(x)
    (grad_v,) = torch.autograd.grad(value.sum(), x, create_graph=True)
    difference = (mb["next_obs"] - x.detach()) / args.dt
    if args.hjb_variant == "simulator-drift":
        mse_f = residual(value, grad_v, mb["drift"], mb["rewards"], args.gamma, args.dt).pow(2).mean(-1)
    elif args.hjb_variant == "two-sample":
        mse_f = two_sample_mse_f(residual(value, grad_v, difference, mb["rewards"], args.gamma, args.dt),
                                 residual(value, grad_v, (mb["next_obs2"] - x.detach()) / args.dt, mb["rewards2"],
                                          args.gamma, args.dt))
    else:  # smooth-steps: the mean over the minibatch's smooth steps (0 where it has none)
        squared = residual(value, grad_v, difference, mb["rewards"], args.gamma, args.dt).pow(2)
        mse_f = (squared * mb["smooth"]).sum(-1) / mb["smooth"].sum(-1).clamp(min=1)
    parts["mse_f"] = mse_f.detach()
    return loss + args.lambda_hjb * mse_f, parts, new_logprob


# ----------------------------------------------------------------------------- rule 4's action sensitivity, per run
def load_agent(run_dir):
    """A finished run's agent (model.pt) and its env id."""
    data = hjbppo.load_file(run_dir, need="model")
    env = hjbppo.make_env(data["args"]["env_id"])
    agent = hjbppo.Agent(env.observation_space.shape[0], env.action_space.shape[0], data["args"]["norm_obs"])
    agent.load_state_dict(data["agent"])
    return agent, data["args"]["env_id"]


def critic(agent):
    return lambda x: agent.value(torch.as_tensor(x)).detach().numpy().astype(np.float64)


def write_sensitivity(run_dir, ppo_dir):
    """RUN/action_sensitivity.json: rule 4's spread of the run's critic and of the same seed's PPO critic over the
    next states of its own policy's sampled actions, and their ratio."""
    agent, env_id = load_agent(run_dir)
    envs, saved = policy_states(env_id, agent)
    with torch.no_grad():
        spread = action_sensitivity(envs, saved, agent, {"critic": critic(agent),
                                                         "ppo": critic(load_agent(ppo_dir)[0])})
    result = {**spread, "relative": spread["critic"] / spread["ppo"], "states": len(saved), "actions": 32,
              "ppo_run": os.path.relpath(ppo_dir, run_dir)}
    hjbppo.save_file(os.path.join(run_dir, "action_sensitivity.json"), json.dumps(result, indent=2).encode())
    return result


def sensitivity_runs(results):
    """(run, PPO run of its seed) for rule 4: every hjb-variants run and its clip-apart comparators (PPO's own too)."""
    from replicate import ARMS, run_dir_of

    spec = ARMS["hjb-variants"]
    for task in spec["tasks"]:
        for seed in range(1, 11):
            ppo = run_dir_of(results, task, "ppo", seed, arm="clip-apart")
            yield from ((run_dir_of(results, task, v, seed, arm=arm), ppo) for v, arm in (
                *((v, "hjb-variants") for v in spec["variants"]), ("hjbppo-consistent", "clip-apart"),
                ("ppo", "clip-apart")))


def main(argv=None):
    p = argparse.ArgumentParser(description="Rule 4's action sensitivity of every finished hjb-variants run and its "
                                "comparators, into each run's action_sensitivity.json (one that has it is skipped)")
    p.add_argument("--results", default="results")
    args = p.parse_args(argv)
    for run_dir, ppo_dir in sensitivity_runs(args.results):
        done = all(os.path.exists(os.path.join(d, "eval.json")) for d in (run_dir, ppo_dir))
        if done and not os.path.exists(os.path.join(run_dir, "action_sensitivity.json")):
            print(f"{run_dir}: relative to PPO's critic {write_sensitivity(run_dir, ppo_dir)['relative']:.3f}",
                  flush=True)


if __name__ == "__main__":
    main()

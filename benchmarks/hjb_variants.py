"""Research variants of eq. (6)'s HJB term (not the paper's; hjbppo.py keeps eq. 6 as printed).

The simulator's drift: eq. (6) replaces Theorem 1's f(x, u) by the finite difference (x_{t+1} - x_t) / dt. Here f is
the simulator's own instantaneous d(obs)/dt at (x_t, u_t): MuJoCo's qacc from mj_forward with the control set, on a
scratch copy of the state (the env's own data, its solver warm start included, is left untouched, so the trajectory
is the default one bit for bit), then the chain rule through each task's observation as a function of the state
(Reacher-v4's env computes its fingertip term from the kinematics of the step's last substep but one). The control
is clipped to the action space, as the env's caller clips it (MuJoCo clamps it to ctrlrange too). Supported:
Hopper-v4, Walker2d-v4, HalfCheetah-v4, Reacher-v4 and the LQR (benchmarks.lqr); any other env is refused in one
line.
"""
import mujoco
import numpy as np

SUPPORTED = ("Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Reacher-v4", "benchmarks.lqr:LinearQuadratic-v0")
VELOCITY_CLIP = {"Hopper-v4": 10.0, "Walker2d-v4": 10.0}  # the observation's clip of qvel (0 derivative where clipped)


class UnsupportedEnv(ValueError):
    pass


def check_supported(env_id):
    """The env ids the drift is defined for; a one-line error for any other."""
    if env_id not in SUPPORTED:
        raise UnsupportedEnv(f"the simulator's drift is defined for {', '.join(SUPPORTED)}, not {env_id}")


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
    return {tuple(sorted((int(c.geom1), int(c.geom2)))) for c in data.contact[:data.ncon]}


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
    import torch

    with torch.no_grad():
        mean = agent.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        eps = torch.randn((n, mean.shape[-1]), generator=generator).numpy()
        return np.clip(mean + agent.actor_logstd.exp().numpy() * eps, space.low, space.high)


def policy_states(env_id, agent, states=100, every=10, seed=0):
    """Rule 4's states (rules.VARIANT_RULES): every `every`-th state of a rollout of the agent's own policy from
    `seed`, each as hjbppo's exact-resume state (envs_state), with the envs they belong to."""
    import torch

    import hjbppo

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
    import torch

    import hjbppo

    generator, spread = torch.Generator().manual_seed(seed), {name: [] for name in critics}
    for state in saved:
        next_obs = []
        for action in sample_actions(agent, state["obs"], actions, generator, envs["envs"][0].action_space):
            hjbppo.restore_envs(envs, state, seed)
            next_obs.append(hjbppo.step_envs(envs, action[None])[1][0])  # the real x', also at an episode's end
        for name, critic in critics.items():
            spread[name].append(float(np.std(critic(np.asarray(next_obs, dtype=np.float32)))))
    return {name: float(np.mean(v)) for name, v in spread.items()}

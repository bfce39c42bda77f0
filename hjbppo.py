"""HJBPPO (Mukherjee & Liu, 2023): PPO-Clipped whose critic is also a physics-informed neural network (PINN).
The only change to PPO is the critic loss (Algorithm 1, line 8), J(phi) = 0.5 MSE_u + lambda_HJB MSE_f, where MSE_f
(eq. 6) is the mean squared HJB residual V(x_t) ln(gamma) + R_t + grad_x V(x_t) . (x_{t+1} - x_t) / dt, grad_x V by
autograd. `--lambda-hjb 0` is plain PPO. Equation numbers are the paper's. Deleting the lines tagged HJBPPO leaves a
working PPO. Top to bottom: the math, the networks, `train` (Algorithm 1) and its steps; then plumbing (no learning)."""
import argparse
import contextlib
import copy
import csv
import errno
import fcntl
import importlib.metadata
import importlib.util
import io
import json
import math
import os
import random
import shlex
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import torch
from torch import nn

PAPER_LAMBDA_HJB = {"Ant-v4": 0.1, "HalfCheetah-v4": 0.1, "Humanoid-v4": 1e-4, "HumanoidStandup-v4": 1.0,  # HJBPPO
                    "InvertedPendulum-v4": 1e-4, "InvertedDoublePendulum-v4": 1e-3, "Reacher-v4": 1.0,  # HJBPPO
                    "Swimmer-v4": 1e-4, "Hopper-v4": 0.1, "Walker2d-v4": 0.1}  # HJBPPO: Table 2
FORMAT = "hjbppo-1"  # tag inside every checkpoint/model file, so a foreign file is recognised
PROGRAM = os.path.splitext(os.path.basename(__file__))[0]  # names the default run directories and the errors
TIMING_COLUMNS = ("sps", "rollout_s", "update_s")
PROGRESS_COLUMNS = ("update", "global_step", *TIMING_COLUMNS, "episodic_return", "mse_u",
                    "mse_f", "mse_f_paper", "mse_f_consistent",  # HJBPPO: the trained form's MSE_f, and both forms
                    "policy_loss", "entropy", "approx_kl", "clipfrac", "explained_variance", "learning_rate",
                    "grad_norm_actor", "grad_norm_critic", "clip_scale_actor", "clip_scale_critic")


# ----------------------------------------------------------------------------- the math (also on [K, B, ...]: K seeds)
def gaussian_logprob(actions, mean, log_std):
    """log N(a | mu, diag(sigma^2)), summed over action dimensions; log_std [..., A] is shared by the batch."""
    z = (actions - mean) * torch.exp(-log_std.unsqueeze(-2))
    return (-0.5 * z.pow(2) - log_std.unsqueeze(-2) - 0.5 * math.log(2 * math.pi)).sum(-1)

def gaussian_entropy(log_std):
    return (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum(-1)

def compute_gae(rewards, values, next_values, terminations, truncations, gamma, gae_lambda):
    """GAE on [T, N] tensors (Algorithm 1, line 4). A truncated step bootstraps from V of its real final obs, and no
    sum crosses an episode end:  delta_t = R_t + gamma (1 - terminated_t) V(x_{t+1}) - V(x_t),
                                 A_t = delta_t + gamma lambda (1 - done_t) A_{t+1},  done = terminated or truncated."""
    term = terminations.to(values.dtype)
    not_done = 1.0 - torch.maximum(term, truncations.to(values.dtype))
    delta = (rewards + gamma * (1.0 - term) * next_values - values).numpy()
    decay = (gamma * gae_lambda * not_done).numpy()
    adv, last = np.zeros_like(delta), np.zeros_like(delta[0])
    for t in reversed(range(len(delta))):  # numpy: a per-step loop of tiny torch ops costs ~10x more
        last = adv[t] = delta[t] + decay[t] * last
    advantages = torch.from_numpy(adv)
    return advantages, advantages + values  # returns: the lambda-return target of MSE_u

def hjb_residual(value, x, next_obs, rewards, gamma, dt, create_graph=True):  # HJBPPO
    # Eq. (6) inside the square, in both forms, from V(x) and one exact grad_x V (x: the leaf V came from).  # HJBPPO
    # Both are -rho V + r + grad_x V . f with f = (x' - x) / dt: the paper form reads rho = -ln(gamma) and  # HJBPPO
    # r = R per second, the consistent one per step (rho = -ln(gamma) / dt, r = R / dt).  # HJBPPO
    #     paper:       V(x) ln(gamma)      + R      + grad_x V(x) . (x' - x) / dt     (eq. 6 as printed)  # HJBPPO
    #     consistent:  V(x) ln(gamma) / dt + R / dt + grad_x V(x) . (x' - x) / dt  # HJBPPO
    # create_graph=True keeps grad_x V differentiable in the critic's parameters (a double backward).  # HJBPPO
    (grad_v,) = torch.autograd.grad(value.sum(), x, create_graph=create_graph, retain_graph=True)  # HJBPPO
    transport = (grad_v * ((next_obs - x.detach()) / dt)).sum(-1)  # HJBPPO: grad_x V . f
    source = value * math.log(gamma) + rewards  # HJBPPO
    return {"paper": source + transport, "consistent": source / dt + transport}  # HJBPPO

def clipped_surrogate_loss(new_logprob, old_logprob, advantages, clip_coef):
    """Negated PPO-Clipped objective L(theta) of Algorithm 1, line 6."""
    ratio = torch.exp(new_logprob - old_logprob)
    clipped = torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    return -torch.min(ratio * advantages, clipped * advantages).mean(-1)

def clip_gradients(params, max_norm, mode):
    """Scales the gradients of params = [actor's, critic's] (each [P], or [K, P] for K seeds) as clip_grad_norm_ does,
    by min(1, max_norm / (norm + 1e-6)): one norm over both networks (joint, as SB3), or each network's own (apart:
    Algorithm 1's two steps, lines 7 and 9). Returns each network's norm before the clip and its factor (logged)."""
    norms = torch.stack([torch.linalg.vector_norm(p.grad, dim=-1) for p in params])
    total = torch.linalg.vector_norm(norms, dim=0, keepdim=True) if mode == "joint" else norms
    scales = (max_norm / (total + 1e-6)).clamp(max=1.0).expand_as(norms)
    for p, scale in zip(params, scales):
        p.grad.mul_(scale.unsqueeze(-1))
    names = ("grad_norm_actor", "grad_norm_critic", "clip_scale_actor", "clip_scale_critic")
    return dict(zip(names, (*norms, *scales)))

def minibatch_loss(agent, mb, args):
    """Algorithm 1, lines 5-9 on a minibatch: L_clip + vf_coef MSE_u + lambda_HJB MSE_f - ent_coef H; its parts too."""
    adv = mb["advantages"]
    if args.norm_adv:
        adv = (adv - adv.mean(-1, keepdim=True)) / (adv.std(-1, keepdim=True) + 1e-8)
    new_logprob = gaussian_logprob(mb["actions"], agent.mean(mb["obs"]), agent.actor_logstd)
    pg_loss = clipped_surrogate_loss(new_logprob, mb["logprobs"], adv, args.clip_coef)  # line 6
    x = mb["obs"]
    x = x.detach().requires_grad_(True)  # HJBPPO: a leaf, so that autograd gives grad_x V of eq. (6)
    new_value = agent.value(x)
    hjb = hjb_residual(new_value, x, mb["next_obs"], mb["rewards"], args.gamma, args.dt,  # HJBPPO: eq. (6)
                       create_graph=args.lambda_hjb > 0)  # HJBPPO: at lambda_hjb = 0 the residual is only logged
    mse_u = (new_value - mb["returns"]).pow(2)  # eq. (8): MSE_u, with the lambda-return target (README)
    parts = {"mse_u": mse_u.mean(-1), "policy_loss": pg_loss}
    parts["mse_f"] = hjb[args.hjb_form].pow(2).mean(-1)  # HJBPPO: MSE_f of the trained form
    # Algorithm 1, line 8: J(phi) = 0.5 MSE_u + lambda_HJB MSE_f (vf_coef = 0.5), added to L_clip as in SB3
    loss = pg_loss + args.vf_coef * parts["mse_u"]
    if args.lambda_hjb > 0:  # HJBPPO
        loss = loss + args.lambda_hjb * parts["mse_f"]  # HJBPPO
    if args.ent_coef:  # a zero weight would still cost its backward
        loss = loss - args.ent_coef * gaussian_entropy(agent.actor_logstd)
    parts["mse_f_paper"] = hjb["paper"].detach().pow(2).mean(-1)  # HJBPPO: both forms, logged
    parts["mse_f_consistent"] = hjb["consistent"].detach().pow(2).mean(-1)  # HJBPPO
    return loss, {k: v.detach() for k, v in parts.items()}, new_logprob


# ----------------------------------------------------------------------------- networks
def layer_init(layer, gain=math.sqrt(2)):
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer

def mlp(n_in, n_out, head_gain):
    return nn.Sequential(layer_init(nn.Linear(n_in, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)), nn.Tanh(),
                         layer_init(nn.Linear(64, n_out), head_gain))

class Agent(nn.Module):
    """Gaussian actor, tanh critic (C-infinity, Theorem 1), both fed the raw x: --norm-obs is their first (frozen per
    update) layer, so grad_x V in the HJB residual is the gradient with respect to x itself."""

    def __init__(self, obs_dim, act_dim, norm_obs=False):
        super().__init__()
        self.norm_obs = norm_obs
        self.actor_mean = mlp(obs_dim, act_dim, 0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(act_dim))  # state-independent log sigma
        self.critic = mlp(obs_dim, 1, 1.0)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_var", torch.ones(obs_dim))
        self.register_buffer("obs_count", torch.zeros((), dtype=torch.float64))

    def normalize(self, x):
        return (x - self.obs_mean) * torch.rsqrt(self.obs_var + 1e-8) if self.norm_obs else x

    def value(self, x):
        return self.critic(self.normalize(x)).squeeze(-1)

    def mean(self, x):
        return self.actor_mean(self.normalize(x))


# ----------------------------------------------------------------------------- Algorithm 1
def train(args):
    """Algorithm 1: alternate a rollout (line 3), advantages (line 4) and an update (lines 5-9)."""
    torch.set_num_threads(args.torch_threads)
    envs = make_envs(args)  # validates env id and spaces before anything is written
    dt = args.dt or getattr(envs["envs"][0].unwrapped, "dt", None)  # HJBPPO: the time step of eq. (6)
    if not dt:  # HJBPPO
        fail(f"{args.env_id} has no env.unwrapped.dt; pass its time step with --dt")  # HJBPPO
    args.dt = float(dt)  # HJBPPO
    T, N, act_dim = args.num_steps, args.num_envs, envs["envs"][0].action_space.shape[0]
    random.seed(args.seed)  # and NumPy's and torch's generators; a resume restores them
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    agent = Agent(envs["envs"][0].observation_space.shape[0], act_dim, args.norm_obs).to(args.device)
    optimizer = make_optimizer(agent, args)
    run = open_run(args, envs, agent, optimizer)  # run["stop"]: set by a SIGINT/SIGTERM, checked after each update
    obs = run["obs"]  # the reset envs' first obs, or a resumed run's envs as its checkpoint left them
    with write_errors_in_one_line(run):  # a full disk: one line, the last checkpoint intact
        while run["update"] < run["num_updates"] and not run["stop"].is_set():
            t0 = time.time()
            # line 3: run pi_theta for T steps, a_t = mu(x_t) + sigma * eps_t
            eps = torch.randn((T, N, act_dim), device=args.device)
            rollout, obs, episodes = collect_rollout(envs, agent, obs, eps)
            # line 4: advantages A_t (GAE) and the lambda-return targets of MSE_u, as one flat batch
            batch = compute_advantages(agent, rollout, args)
            rollout_s, t0 = time.time() - t0, time.time()
            # lines 5-9: epochs of minibatch steps on L_clip + 0.5 MSE_u + lambda_HJB MSE_f
            perms = [torch.randperm(T * N, device=args.device) for _ in range(args.update_epochs)]
            losses, new_logprobs = update_networks(agent, optimizer, batch, perms, args)
            run["update"], run["global_step"] = run["update"] + 1, run["global_step"] + T * N
            log_update(run, args, batch, episodes, losses, new_logprobs, gaussian_entropy(agent.actor_logstd).item(),
                       optimizer.param_groups[0]["lr"], rollout_s, time.time() - t0)
            if not all(math.isfinite(v) for v in losses.values()):
                close_files(run)
                fail(f"a loss became non-finite at update {run['update']} ({losses}); lower --learning-rate"
                     + " or --lambda-hjb"  # HJBPPO
                     + f". Logs so far are in {run['dir']}", code=1)
            every = args.checkpoint_every or run["num_updates"]  # 0: only at the end (close_run: on signals)
            if run["update"] % every == 0 or run["update"] == run["num_updates"]:
                checkpoint(run, args, obs)
        return close_run(run, args, agent, obs)

def collect_rollout(envs, agent, obs, eps):
    """Algorithm 1, line 3: T steps of a_t = mu(x_t) + sigma eps_t, eps [T, N, A]. Returns the rollout (numpy
    [T, N, ...], next_obs the real x_{t+1}), the next obs, and each ended episode's (step, return, length)."""
    T, N, act_dim = eps.shape
    noise = (agent.actor_logstd.exp() * eps).detach().cpu().numpy()
    policy_mean, space = numpy_policy_mean(agent), envs["envs"][0].action_space
    ro = {"obs": np.zeros((T, N, obs.shape[-1]), np.float32), "next_obs": np.zeros((T, N, obs.shape[-1]), np.float32),
          "actions": np.zeros((T, N, act_dim), np.float32), "rewards": np.zeros((T, N), np.float32),
          "terminations": np.zeros((T, N), bool), "truncations": np.zeros((T, N), bool)}
    episodes = []
    for t in range(T):
        ro["obs"][t] = obs
        ro["actions"][t] = policy_mean(ro["obs"][t]) + noise[t]  # stored unclipped; env gets it clipped
        obs, ro["next_obs"][t], ro["rewards"][t], ro["terminations"][t], ro["truncations"][t], ended = step_envs(
            envs, np.clip(ro["actions"][t], space.low, space.high))
        episodes += [((t + 1) * N, episodic_return, length) for episodic_return, length in ended]
    return ro, obs, episodes

def compute_advantages(agent, ro, args):
    """Algorithm 1, line 4: V(x_t), V(x_{t+1}), old log-probabilities and GAE; the flat batch [T * N, ...] to sample."""
    T, N = ro["rewards"].shape
    flat = {k: torch.from_numpy(ro[k]).to(args.device).reshape(T * N, -1) for k in ("obs", "next_obs", "actions")}
    rewards = torch.from_numpy(ro["rewards"])
    with torch.no_grad():
        values = agent.value(flat["obs"]).cpu().reshape(T, N)
        next_values = agent.value(flat["next_obs"]).cpu().reshape(T, N)
        logprobs = gaussian_logprob(flat["actions"], agent.mean(flat["obs"]), agent.actor_logstd)
    advantages, returns = compute_gae(rewards, values, next_values, torch.from_numpy(ro["terminations"]),
                                      torch.from_numpy(ro["truncations"]), args.gamma, args.gae_lambda)
    batch = {k: v.to(args.device).reshape(-1) for k, v in (("advantages", advantages), ("returns", returns),
                                                            ("values", values))}
    batch["rewards"], batch["next_obs"] = rewards.to(args.device).reshape(-1), flat["next_obs"]  # HJBPPO: eq. (6)
    return {"obs": flat["obs"], "actions": flat["actions"], "logprobs": logprobs, **batch}

def update_networks(agent, optimizer, batch, perms, args):
    """Algorithm 1, lines 5-9: minibatch Adam steps on minibatch_loss per epoch's permutation, as SB3; mean losses."""
    batch_size, mbs = len(batch["obs"]), args.minibatch_size
    flat_params = [p for group in optimizer.param_groups for p in group["params"]]
    losses, new_logprobs = [], torch.zeros((len(perms), batch_size), dtype=batch["logprobs"].dtype, device=args.device)
    for epoch, perm in enumerate(perms):
        shuffled = {k: v[perm] for k, v in batch.items()}  # one gather per epoch; minibatches are views
        for start in range(0, batch_size, mbs):
            loss, parts, new_logprob = minibatch_loss(agent, {k: v[start:start + mbs] for k, v in shuffled.items()},
                                                      args)
            optimizer.zero_grad(set_to_none=False)  # the grads stay views into make_optimizer's buffers
            loss.backward()
            clipped = clip_gradients(flat_params, args.max_grad_norm, args.clip_grad)
            optimizer.step()
            losses.append({**parts, **clipped})
            new_logprobs[epoch, perm[start:start + mbs]] = new_logprob.detach()
    if args.norm_obs:  # frozen during the update above; refreshed for the next rollout
        agent.obs_mean, agent.obs_var, agent.obs_count = update_running_moments(
            agent.obs_mean, agent.obs_var, agent.obs_count, batch["obs"])
    return {k: v.item() for k, v in mean_losses(losses).items()}, new_logprobs

def mean_losses(losses):
    """{name: mean over the minibatches} of the loss parts. A float32 mean of stacked columns can depend on the stack's
    width, so the groups are fixed: PPO's columns are the same means whether or not the HJB group is logged."""
    means, groups = {}, [("mse_u", "policy_loss"), ("grad_norm_actor", "grad_norm_critic")]
    groups.append(("clip_scale_actor", "clip_scale_critic"))
    groups.append(("mse_f", "mse_f_paper", "mse_f_consistent"))  # HJBPPO
    for keys in groups:
        stacked = torch.stack([torch.stack([m[k] for k in keys], -1) for m in losses])  # [minibatches, ..., keys]
        means.update(zip(keys, stacked.mean(0).unbind(-1)))
    return means

def update_running_moments(mean, var, count, batch):  # --norm-obs: merge a batch in (Chan et al.'s formula)
    b, n = batch.double(), batch.shape[0]
    total, delta = count + n, b.mean(0) - mean.double()
    new_var = (var.double() * count + b.var(0, unbiased=False) * n + delta**2 * count * n / total) / total
    return (mean.double() + delta * n / total).to(mean.dtype), new_var.to(var.dtype), total


# ----------------------------------------------------------------------------- plumbing (no learning below)
def fail(message, code=2):  # one line that says what to change, named as argparse names the program; no traceback
    print(f"{os.path.basename(sys.argv[0])}: error: {message}", file=sys.stderr)
    raise SystemExit(code)

def parse_args(argv=None):
    """The flags given (parsed once) over the defaults, or with --resume over the run's saved arguments."""
    p = argparse.ArgumentParser(description="PPO-Clipped with SB3's defaults, one file (CleanRL's layout)",
                                argument_default=argparse.SUPPRESS, allow_abbrev=False)  # a flag not given is absent
    p.description = __doc__.split("\n")[0]  # HJBPPO
    p.error = lambda message: fail(f"{message} (python {PROGRAM}.py --help lists the flags)")
    defaults = {}

    def a(flag, default, help, group=p, **kwargs):
        defaults[flag[2:].replace("-", "_")] = default
        group.add_argument(flag, help=f"{help} (default: {default})", **kwargs)
    a("--env-id", "Reacher-v4", "Gymnasium id with Box observations and actions")
    a("--total-timesteps", 1_000_000, "paper: 1M (10M on some tasks)", type=integer)
    a("--num-envs", 1, "parallel envs (SB3 default)", type=integer)
    a("--seed", 1, "seeds python, numpy, torch and the envs; also the eval episodes", type=integer)
    a("--num-steps", 2048, "Table 1: horizon T per env per update", type=integer)
    a("--learning-rate", 3e-4, "Table 1: Adam stepsize (alpha_1, actor)", type=float)
    a("--critic-learning-rate", None, "Algorithm 1: alpha_2; None: --learning-rate", type=float)
    a("--update-epochs", 10, "Table 1: epochs per update", type=integer)
    a("--minibatch-size", 64, "Table 1: minibatch size", type=integer)
    a("--gamma", 0.99, "Table 1: discount", type=float)
    a("--gae-lambda", 0.95, "Table 1: GAE parameter", type=float)
    a("--lambda-hjb", None, "Table 2 weight of MSE_f; None: the paper's", type=float)  # HJBPPO
    a("--hjb-form", "paper", "paper: eq. (6) as printed", choices=("paper", "consistent"))  # HJBPPO
    a("--dt", None, "env time step of eq. (6); None: env.unwrapped.dt", type=float)  # HJBPPO
    a("--clip-coef", 0.2, "SB3 default: clip range epsilon", type=float)
    a("--ent-coef", 0.0, "SB3 default", type=float)
    a("--vf-coef", 0.5, "SB3 default; gives Algorithm 1's 0.5 * MSE_u", type=float)
    a("--max-grad-norm", 0.5, "SB3 default", type=float)
    a("--clip-grad", "joint", "joint: one norm over actor and critic (SB3); apart: each network's own (Algorithm 1, "
      "lines 7 and 9)", choices=("joint", "apart"))
    a("--norm-adv", True, "SB3 default: per-minibatch", action=argparse.BooleanOptionalAction)
    a("--norm-obs", False, "running observation normalisation inside the networks", action="store_true")
    a("--torch-threads", 1, "torch's CPU threads (small MLPs run fastest on one)", type=integer)
    a("--device", "cpu", "torch device of the networks, e.g. cuda (the envs run on the CPU)")
    a("--run-dir", "runs", "parent folder of the run directories (CleanRL's layout)")
    a("--exp-name", PROGRAM, "the experiment's name, in the default --run-name")
    a("--run-name", None, "run directory in --run-dir; None: <env>__<exp-name>__<seed>__<unix time>")
    a("--track", False, "mirror the TensorBoard logs to Weights & Biases (pip install wandb)", action="store_true")
    a("--wandb-project-name", PROGRAM, "W&B project of --track")
    a("--wandb-entity", None, "W&B entity (user or team) of --track; None: W&B's default")
    a("--save-model", True, "write model.pt at the end", action=argparse.BooleanOptionalAction)
    a("--capture-video", False, "record the evaluation episodes to <run>/videos/ as MP4", action="store_true")
    a("--eval-episodes", 10, "deterministic episodes u(x) = mu(x) at the end / with --eval", type=integer)
    a("--checkpoint-every", 50, "updates between checkpoints (0: at the end and on signals)", type=integer)
    only_one = p.add_mutually_exclusive_group()
    a("--resume", None, "continue a run in its own directory", only_one, metavar="RUN_DIR_OR_CHECKPOINT")
    a("--eval", None, "evaluate a saved policy; no training", only_one, metavar="RUN_DIR_OR_MODEL")
    given = vars(p.parse_args(argv))
    args = argparse.Namespace(**{**defaults, **given})
    if args.resume:  # the arguments the run was last started with (its config.json); only --total-timesteps may change
        if os.path.basename(args.resume) == "checkpoint.pt":  # its run; any other path is a run directory or refused
            args.resume = os.path.dirname(args.resume) or "."
        try:
            with open(os.path.join(args.resume, "config.json")) as f:
                if not set(defaults) <= set(saved := json.load(f)["args"]):  # every flag's value, or no run's config
                    raise KeyError(min(set(defaults) - set(saved)))
        except (OSError, ValueError, KeyError, TypeError) as e:
            fail(f"cannot read {args.resume}/config.json ({type(e).__name__} {e}); pass a run this program wrote")
        for k, v in given.items():
            if k not in ("resume", "total_timesteps") and saved.get(k) != v:
                fail(f"--{k.replace('_', '-')} {v} contradicts the resumed run's {saved.get(k)}; drop the flag")
        total = given.get("total_timesteps", saved["total_timesteps"])
        args = argparse.Namespace(**{**vars(args), **saved, "resume": args.resume, "total_timesteps": total})
    return check_args(args) if args.eval else check_machine(check_args(args))

def integer(text):  # argparse type: 1000000, 1_000_000 and 1e6 alike (exact below 2**53); 1.5 is refused
    if not (value := float(text)).is_integer():  # not a number at all: argparse reports the ValueError
        raise argparse.ArgumentTypeError(f"{text} is not a whole number")
    return int(value)

def check_args(args):
    task = args.env_id[:-1] + "4" if args.env_id.endswith("-v5") else args.env_id  # HJBPPO: v5 is the same robot
    if args.lambda_hjb is None and task not in PAPER_LAMBDA_HJB:  # HJBPPO
        fail(f"the paper has no lambda_HJB for {args.env_id}; pass --lambda-hjb (0 for plain PPO)")  # HJBPPO
    args.lambda_hjb = PAPER_LAMBDA_HJB[task] if args.lambda_hjb is None else args.lambda_hjb  # HJBPPO
    args.critic_learning_rate = args.learning_rate if args.critic_learning_rate is None else args.critic_learning_rate
    batch, top = args.num_steps * args.num_envs, 2**32 - 1 - args.total_timesteps - args.num_envs  # env seeds add both
    rules = [(n, getattr(args, n) > 0, "be positive") for n in (
        "num_envs", "num_steps", "update_epochs", "minibatch_size", "total_timesteps", "torch_threads", "learning_rate",
        "critic_learning_rate", "max_grad_norm", "eval_episodes")]
    rules += [(n, getattr(args, n) >= 0, "be >= 0") for n in ("checkpoint_every", "clip_coef", "vf_coef", "ent_coef")]
    rules += [("gamma", 0 < args.gamma <= 1, "lie in (0, 1]"),
              ("gae_lambda", 0 <= args.gae_lambda <= 1, "lie in [0, 1]")]
    rules += [(n, math.isfinite(v), "be finite") for n, v in vars(args).items() if isinstance(v, float)]
    rules += [("lambda_hjb", args.lambda_hjb >= 0, "be >= 0")]  # HJBPPO
    rules += [("dt", args.dt is None or args.dt > 0, "be positive")]  # HJBPPO
    rules += [("minibatch_size", args.minibatch_size <= batch, f"not exceed the rollout ({batch} steps)"),
              ("total_timesteps", args.total_timesteps >= batch, f"be at least one rollout ({batch} steps)"),
              ("seed", 0 <= args.seed <= top, f"lie in [0, {top}] (NumPy's seeds are 32-bit; env seeds add the step)")]
    for name, ok, rule in rules:
        if not ok:
            fail(f"--{name.replace('_', '-')} must {rule}, got {getattr(args, name)}")
    if args.run_name is not None and not args.resume and os.path.exists(os.path.join(args.run_dir, args.run_name)):
        fail(f"{os.path.join(args.run_dir, args.run_name)} exists; pick another --run-name, or --resume it")
    return args

def check_machine(args):  # what the machine must offer (device, renderer), checked before anything is written
    try:
        torch.zeros(1, device=args.device)
    except Exception as e:  # an unknown device string, or a torch built without that backend
        fail(f"--device {args.device} is not usable here ({str(e).splitlines()[0]}); use --device cpu")
    if args.track and not importlib.util.find_spec("wandb"):
        fail("--track needs wandb: pip install -r requirements-extras.txt" + ", or drop --track" * (not args.resume))
    if args.capture_video:  # the renderer, tried now rather than once training has ended
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless MuJoCo; read when mujoco is first imported
        try:
            import moviepy  # noqa: F401  (RecordVideo writes MP4 through it)
            (env := make_env(args.env_id, render_mode="rgb_array")).reset(seed=0)
            env.render()
        except Exception as e:
            fail(f"--capture-video cannot render {args.env_id} ({type(e).__name__}: {str(e).splitlines()[0][:80]}); "
                 "install moviepy and libegl1 (MUJOCO_GL=egl) or libosmesa6 (MUJOCO_GL=osmesa), see docs/usage.md")
    return args

def quiet_libraries():  # notes that are not the user's: Gymnasium's on v4, RecordVideo's and MuJoCo's
    warnings.filterwarnings("ignore", r".*(is out of date|Unable to save last video|Overwriting existing videos)")
    threading.excepthook = lambda hook_args: type(hook_args.thread).__name__ == "_AsyncWriterThread" or \
        threading.__excepthook__(hook_args)  # TensorBoard's writer on a full disk: its next write raises it in train
    if importlib.util.find_spec("mujoco"):  # MuJoCo's warnings in one line each, less the v4 models' deprecations
        __import__("mujoco").set_mju_user_warning(lambda text: "deprecated" in text or print(text, file=sys.stderr))

def make_env(env_id, **kwargs):
    quiet_libraries()
    try:
        env = gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError) as e:  # a package the env needs; an unknown id; a module:Env's module missing
        fail(f"{env_id} needs a package that is not installed: {e}" if isinstance(e, gym.error.DependencyNotInstalled)
             else f"unknown environment {env_id!r} ({e}); pass a registered Gymnasium id, e.g. Reacher-v4")
    for name, space in (("action", env.action_space), ("observation", env.observation_space)):
        if not isinstance(space, gym.spaces.Box):
            fail(f"{env_id} has a {type(space).__name__} {name} space; a Gaussian policy needs a continuous (Box) one")
    return gym.wrappers.FlattenObservation(env) if len(env.observation_space.shape) != 1 else env

def make_envs(args):  # the envs and each one's running episode return and length (see step_envs)
    return {"envs": [make_env(args.env_id) for _ in range(args.num_envs)], "returns": np.zeros(args.num_envs),
            "lengths": np.zeros(args.num_envs, dtype=int)}

def reset_envs(envs, seed):  # as SyncVectorEnv.reset(seed=seed): env i is seeded with seed + i
    envs["returns"][:], envs["lengths"][:] = 0.0, 0
    return np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs["envs"])])

def step_envs(envs, actions):
    """Speed trick for gym.vector.SyncVectorEnv (SAME_STEP autoreset) in gym.wrappers.vector.RecordEpisodeStatistics:
    the obs to act on next, the real x_{t+1} (at an episode's end its final obs, not the reset obs: that jump is no
    dynamics), rewards, terminated, truncated, and the ended episodes' (return, length)."""
    steps = [env.step(action) for env, action in zip(envs["envs"], actions)]
    next_obs, rewards, terminated, truncated = (np.array([step[i] for step in steps]) for i in range(4))
    envs["returns"] += rewards
    envs["lengths"] += 1
    ended = np.flatnonzero(terminated | truncated)
    episodes = [(float(envs["returns"][i]), int(envs["lengths"][i])) for i in ended]
    envs["returns"][ended], envs["lengths"][ended] = 0.0, 0
    obs = next_obs.copy()
    for i in ended:
        obs[i] = envs["envs"][i].reset()[0]
    return obs, next_obs, rewards, terminated, truncated, episodes

def envs_state(envs, obs):
    """What the envs' next steps depend on, for an exact resume: per layer (wrappers, then the unwrapped env), each
    attribute that is data (numbers, arrays, their tuples, lists, dicts), a generator or MuJoCo's mjData, by name;
    spaces, spec, MuJoCo's model and renderer are configuration; anything else (a Box2D world) is "unsaved"."""
    states, unsaved = [], []
    for env in envs["envs"]:
        states.append(layers := [])
        for layer in env_layers(env):
            layers.append(saved := {})
            for k, v in vars(layer).items():
                if isinstance(v, (gym.Env, gym.Space)) or type(v).__name__ in ("EnvSpec", "MjModel", "MujocoRenderer"):
                    continue
                if type(v).__name__ == "MjData":
                    v = {a: x for a in dir(v) if isinstance(x := getattr(v, a), np.ndarray)} | {"time": v.time}
                try:
                    saved[k] = copy_data(v.bit_generator.state if isinstance(v, np.random.Generator) else v)
                except TypeError:
                    unsaved.append(f"{type(layer).__name__}.{k}")
    return {"obs": obs.copy(), "returns": envs["returns"].copy(), "lengths": envs["lengths"].copy(), "envs": states,
            "unsaved": sorted(set(unsaved))}

def restore_envs(envs, state, seed):  # envs_state's inverse; returns the obs to act on next
    envs["exact"] = not state["unsaved"]
    if state["unsaved"]:  # fresh episodes, seeded by the step
        print(f"resume: {', '.join(state['unsaved'])} cannot be saved, so the episodes start afresh (not exact)")
        return reset_envs(envs, seed)
    envs["returns"][:], envs["lengths"][:] = state["returns"], state["lengths"]
    for env, layers in zip(envs["envs"], state["envs"], strict=True):
        env.reset()  # Gymnasium's order check; all that it changes is then overwritten
        for layer, saved in zip(env_layers(env), layers, strict=True):
            for k, v in saved.items():
                if type(now := getattr(layer, k)).__name__ == "MjData":
                    now.time = v["time"]  # the state is read, not consumed: it may be restored again
                    for a, x in v.items():  # those of another size (contacts, constraints) are redone each step
                        if a != "time" and (array := getattr(now, a)).shape == x.shape:
                            array[...] = x
                elif isinstance(now, np.random.Generator):
                    now.bit_generator.state = v
                else:
                    setattr(layer, k, v)
    return state["obs"].copy()

def env_layers(env):  # the wrappers, outermost first, then the unwrapped env
    return [env, *env_layers(env.env)] if hasattr(env, "env") else [env]

def copy_data(v):  # a copy of v where it is data, which a checkpoint holds (below); a TypeError for anything else
    if isinstance(v, (np.ndarray, np.generic)) and not v.dtype.hasobject or v is None or type(v) in (
            bool, int, float, str, bytes):
        return copy.copy(v)
    if type(v) in (tuple, list) or type(v) is dict and all(type(k) is str for k in v):
        return {k: copy_data(x) for k, x in v.items()} if type(v) is dict else type(v)(map(copy_data, v))
    raise TypeError(type(v).__name__)

# NumPy's arrays and scalars, as torch.load(weights_only=True) reads them back from a checkpoint (the envs' state)
torch.serialization.add_safe_globals([np.ndarray, np.dtype, np._core.multiarray._reconstruct, bytes,
                                      np._core.multiarray.scalar, *(getattr(np.dtypes, n) for n in np.dtypes.__all__)])

def make_optimizer(agent, args):  # speed trick for Adam([actor at alpha_1, critic at alpha_2], eps=1e-5)
    groups = []
    for params, lr in (([*agent.actor_mean.parameters(), agent.actor_logstd], args.learning_rate),
                       (list(agent.critic.parameters()), args.critic_learning_rate)):
        flat = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in params]))  # Adam and clipping: 2 tensors, not 13
        flat.grad = torch.zeros_like(flat)
        for p, data, grad in zip(params, *(t.split([q.numel() for q in params]) for t in (flat.data, flat.grad))):
            p.data, p.grad = data.view_as(p), grad.view_as(p)
        groups.append({"params": [flat], "lr": lr})
    return torch.optim.Adam(groups, eps=1e-5, fused=agent.obs_mean.device.type in ("cpu", "cuda"))

def numpy_policy_mean(agent):  # speed trick for agent.mean(x).numpy(): ~6 us a step, not torch's ~35
    layers = [(m.weight.detach().cpu().numpy().T.copy(), m.bias.detach().cpu().numpy().copy())
              for m in agent.actor_mean if isinstance(m, nn.Linear)]
    shift = agent.obs_mean.cpu().numpy().copy() if agent.norm_obs else 0.0
    scale = torch.rsqrt(agent.obs_var + 1e-8).cpu().numpy() if agent.norm_obs else 1.0
    return lambda x: numpy_mlp(x, layers, shift, scale)

def numpy_mlp(x, layers, shift, scale):  # the actor's tanh MLP on numpy arrays (the seed-batched engine's too)
    h = (x - shift) * scale
    for weight, bias in layers[:-1]:
        h = np.tanh(h @ weight + bias)
    return h @ layers[-1][0] + layers[-1][1]

def open_run(args, envs, agent, optimizer):  # directory, logs, counters, signals; on --resume, the checkpoint's
    run = {"update": 0, "global_step": 0, "num_updates": args.total_timesteps // (args.num_steps * args.num_envs),
           "recent_returns": deque(maxlen=50), "envs": envs, "agent": agent, "optimizer": optimizer,
           "stop": threading.Event()}
    if args.resume:  # all that checkpoint() saved, once no other process trains the run
        for locked in (False, True):  # checked first, so a refused resume writes nothing; read again under the lock
            run["lock"], ckpt = locked and lock_run_dir(args.resume), load_file(args.resume, need="checkpoint")
            run.update({k: ckpt[k] for k in ("update", "global_step")}, dir=args.resume)
            finished = run["update"] == run["num_updates"] and os.path.exists(os.path.join(args.resume, "eval.json"))
            if run["update"] > run["num_updates"] or finished:
                fail(f"{args.resume} has trained {run['global_step']} steps; pass more --total-timesteps, or --eval it")
        agent.load_state_dict(ckpt["agent"]), optimizer.load_state_dict(ckpt["optimizer"])
        run["recent_returns"].extend(ckpt["recent_returns"])
        run["obs"] = restore_envs(envs, ckpt["envs"], args.seed + run["global_step"])
        random.setstate((rng := ckpt["rng"])["python"]), np.random.set_state(rng["numpy"])
        torch.set_rng_state(rng["torch"])
        if "device" in rng:
            torch.cuda.set_rng_state(rng["device"], agent.obs_mean.device)
        print(f"resuming {run['dir']} at update {run['update']}, step {run['global_step']}")
    else:  # a new directory, never an existing run's
        name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run["dir"] = make_run_dir(os.path.join(args.run_dir, name), "--run-dir")
        run["lock"] = lock_run_dir(run["dir"])
        run["obs"] = reset_envs(envs, args.seed)
    with write_errors_in_one_line(run):  # config.json and the logs' first writes
        open_logs(run, args, f"{PROGRAM}.py", resumed=bool(args.resume))
    stop_on_signals(run)
    return run

def stop_on_signals(run, until="this update"):  # a first SIGINT/SIGTERM sets run["stop"]: finish `until`,
    def handler(signum, frame):  # checkpoint and exit; a second exits at once
        if run["stop"].is_set():
            raise SystemExit(128 + signum)
        run["signal"] = signum
        run["stop"].set()
        print(f"\n{signal.Signals(signum).name}: stopping after {until} (again to quit now)", file=sys.stderr)
    run["previous_handlers"] = signal.signal(signal.SIGINT, handler), signal.signal(signal.SIGTERM, handler)

def make_run_dir(path, flag):
    try:  # tried, not predicted: as root os.access says yes to /proc, where mkdir fails
        os.makedirs(path)
    except OSError as e:
        fail(f"{flag} {path} cannot be created ({e.strerror}); pick another")
    return path

def lock_run_dir(path, name="run.lock"):  # one trainer per run directory: a POSIX lock,
    try:  # the process's own, freed when it ends, however (no stale lock)
        lock = open(os.path.join(path, name), "a+")
    except OSError as e:  # a read-only directory: nothing can be trained in it
        fail(f"{path} cannot be trained in ({e.strerror}); resume a writable copy of it")
    try:
        fcntl.lockf(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except (BlockingIOError, PermissionError):
        fail(f"{path} is being trained by {open(lock.name).read() or 'another process'}; let it finish or stop it "
             "first")
    with contextlib.suppress(OSError):  # the holder, for that message; the lock works without it
        lock.truncate(0), lock.write(f"pid {os.getpid()} on host {os.uname().nodename}"), lock.flush()
    return lock

def open_logs(run, args, engine, resumed):  # config.json (with a record of every resume), TensorBoard and the CSVs
    if old := json.load(open(os.path.join(run["dir"], "config.json"))) if resumed else {}:  # a resume's: its record
        trim_logs(run["dir"], run["update"], run["global_step"])  # and the rows past the checkpoint go
    config = {"args": vars(args), "engine": engine, "env_version": args.env_id[-2:]}  # a resume may extend the run
    config.update(dt=args.dt, lambda_hjb=args.lambda_hjb)  # HJBPPO
    config["versions"] = {"python": sys.version.split()[0], "cpu": torch.backends.cpu.get_cpu_capability(),
                          "commit": git_commit(), **{n: importlib.metadata.version(n) for n in (
                              "torch", "gymnasium", "mujoco", "numpy")}}  # cpu: float32 kernels
    config["resumes"] = old.get("resumes", []) + [resume_record(run, engine, run["envs"].get("exact"))] * resumed
    if args.track:  # before TensorBoard's writer, which W&B then mirrors; a resume continues the same W&B run
        config["wandb_id"] = old.get("wandb_id") or os.urandom(4).hex()
        __import__("wandb").init(project=args.wandb_project_name, entity=args.wandb_entity, id=config["wandb_id"],
                                 resume="allow", name=os.path.basename(run["dir"]), config=vars(args),
                                 sync_tensorboard=True)
    save_file(os.path.join(run["dir"], "config.json"), json.dumps(config, indent=2).encode())
    from torch.utils.tensorboard import SummaryWriter  # late: slow to import; purge_step hides redone steps
    run["writer"] = SummaryWriter(run["dir"], purge_step=run["global_step"] + 1 if resumed else None)
    for name, header in (("progress", run.setdefault("columns", PROGRESS_COLUMNS)),  # a research variant adds its own
                         ("episodes", ("global_step", "episodic_return", "episodic_length"))):
        run[name + "_file"] = open(os.path.join(run["dir"], name + ".csv"), "a", newline="")
        run[name] = csv.writer(run[name + "_file"])
        if run[name + "_file"].tell() == 0:  # a new run (a resumed one appends)
            run[name].writerow(header)
    run["start_time"], run["start_step"] = time.time(), run["global_step"]

def resume_record(run, engine, exact):  # where a resume continued, with what program, and whether exactly
    return {"update": run["update"], "global_step": run["global_step"], "engine": engine, "commit": git_commit(),
            "env_state": "exact" if exact else "fresh episodes", "time": time.strftime("%FT%T%z")}

def git_commit():  # the program's version where it runs from a git checkout; None elsewhere
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=40"], capture_output=True,
                              cwd=os.path.dirname(os.path.abspath(__file__)), text=True).stdout.strip() or None

def trim_logs(run_dir, update, global_step):  # on resume: rows past the checkpoint, or cut short by a full disk, go
    for name, column, last in (("progress", "update", update), ("episodes", "global_step", global_step)):
        with open(path := os.path.join(run_dir, name + ".csv"), newline="") as f:
            rows = list(csv.reader(f))
        keep = [rows[0]] + [r for r in rows[1:] if len(r) == len(rows[0]) and int(r[rows[0].index(column)]) <= last]
        csv.writer(text := io.StringIO()).writerows(keep)
        save_file(path, text.getvalue().encode())

def checkpoint(run, args, obs):  # at an update's end: all that the next update depends on
    rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if (device := run["agent"].obs_mean.device).type == "cuda":  # every generator a run draws from, the device's too
        rng["device"] = torch.cuda.get_rng_state(device)
    save_file(os.path.join(run["dir"], "checkpoint.pt"), {
        "format": FORMAT, "columns": list(PROGRESS_COLUMNS), "args": vars(args), "agent": run["agent"].state_dict(),
        "optimizer": run["optimizer"].state_dict(), "update": run["update"], "global_step": run["global_step"],
        "recent_returns": list(run["recent_returns"]), "rng": rng, "envs": envs_state(run["envs"], obs)})

def save_file(path, data):  # via a .tmp and a rename: a failed write leaves the old file, no .tmp
    if not isinstance(data, bytes):  # serialised in memory: torch's own short write is no OSError
        torch.save(data, buffer := io.BytesIO())
        data = buffer.getvalue()
    try:
        with open(path + ".tmp", "wb") as f:
            f.write(data)
        os.replace(path + ".tmp", path)
    except OSError as e:
        with contextlib.suppress(FileNotFoundError):
            os.remove(path + ".tmp")
        raise OSError(e.errno, e.strerror, path) from None  # f.write's error does not name the file

def log_update(run, args, batch, episodes, losses, new_logprobs, entropy, learning_rate, rollout_s, update_s):
    """A progress row, TensorBoard scalars and a console line; the HJB loss at any lambda, as the paper."""
    start_step = run["global_step"] - len(batch["obs"])
    logratio = new_logprobs - batch["logprobs"]  # at each minibatch's step, as CleanRL and SB3 report them
    ratio, var_y = logratio.exp(), batch["returns"].var().item()
    sps = (run["global_step"] - run["start_step"]) / (time.time() - run["start_time"])
    for step, episodic_return, length in episodes:
        run["recent_returns"].append(episodic_return)
        run["episodes"].writerow((start_step + step, episodic_return, length))
        run["writer"].add_scalar("charts/episodic_return", episodic_return, start_step + step)
        run["writer"].add_scalar("charts/episodic_length", length, start_step + step)
    row = {"update": run["update"], "global_step": run["global_step"], "sps": f"{sps:.1f}",
           "rollout_s": f"{rollout_s:.3f}", "update_s": f"{update_s:.3f}",
           "episodic_return": float(np.mean(run["recent_returns"])) if run["recent_returns"] else float("nan"),
           **losses, "entropy": entropy, "approx_kl": ((ratio - 1) - logratio).mean().item(),
           "clipfrac": ((ratio - 1).abs() > args.clip_coef).float().mean().item(),
           "explained_variance": float("nan") if var_y == 0 else
           1 - (batch["returns"] - batch["values"]).var().item() / var_y, "learning_rate": learning_rate}
    run["progress"].writerow([row[k] for k in run["columns"]])
    run["progress_file"].flush(), run["episodes_file"].flush()
    for tag, value in {"charts/SPS": sps, "charts/learning_rate": learning_rate, **{"losses/" + k: row[k] for k in
                       run["columns"][6:] if k != "learning_rate"}}.items():  # mse_u to clip_scale_critic
        run["writer"].add_scalar(tag, value, run["global_step"])
    total = run["num_updates"] * len(batch["obs"])
    print(f"update {run['update']}/{run['num_updates']} | step {run['global_step']}/{total} | {sps:.0f} SPS | "
          f"return(50) {row['episodic_return']:.2f} | mse_u {row['mse_u']:.4g} | "
          f"mse_f {row['mse_f']:.4g} | "  # HJBPPO
          f"left {time.strftime('%H:%M:%S', time.gmtime((total - run['global_step']) / max(sps, 1e-9)))}", flush=True)

@contextlib.contextmanager
def write_errors_in_one_line(run, again=None):  # a failed write: one line naming the file, the cause, what to do
    try:
        yield
    except OSError as e:  # moviepy's has no errno: its text names the MP4, and ffmpeg's log the OS error
        close_files(run, after_error=True)
        video, log = str(e).partition("while writing file ")[2].partition(":\n")[::2]
        cause = e.strerror or next((os.strerror(n) for n in errno.errorcode if os.strerror(n) in log), str(e)[:80])
        resume = "resume with: " + shlex.join([sys.executable, os.path.relpath(__file__), "--resume", run["dir"]])
        again = again or (resume if os.path.exists(run["dir"] + "/checkpoint.pt") else "no checkpoint yet: start again")
        fail(f"cannot write {e.filename or video or 'the logs in ' + run['dir']} ({cause}); {again}", 1)

def close_files(run, after_error=False):
    envs = run["envs"]["envs"] if run.get("envs") else []
    for f in [*envs, *filter(None, map(run.get, ("writer", "progress_file", "episodes_file")))]:  # those opened yet
        with contextlib.suppress(*[OSError] * after_error):  # after a failed write, their buffers fail again
            f.close()
    stopping = run.get("stop") is not None and run["stop"].is_set()  # our handler stays: a second signal exits 128+n
    for signum, previous in zip((signal.SIGINT, signal.SIGTERM), () if stopping else run.get("previous_handlers", ())):
        signal.signal(signum, previous)

def close_run(run, args, agent, obs):  # model.pt and the evaluation; after a signal, a checkpoint and exit
    if run["stop"].is_set():
        checkpoint(run, args, obs)  # still under our handler: a second signal now exits, the old checkpoint intact
        signal.signal(signal.SIGINT, signal.SIG_IGN), signal.signal(signal.SIGTERM, signal.SIG_IGN)  # then exit 128 + n
        close_files(run)
        resume = shlex.join([sys.executable, os.path.relpath(__file__), "--resume", run["dir"]])
        print(f"interrupted at update {run['update']}/{run['num_updates']}; checkpoint in {run['dir']}/checkpoint.pt"
              f"\nresume with: {resume}", file=sys.stderr)
        raise SystemExit(128 + run["signal"])
    if args.save_model:
        save_file(run["dir"] + "/model.pt", {"format": FORMAT, "args": vars(args), "agent": agent.state_dict()})
    videos = os.path.join(run["dir"], "videos") if args.capture_video else None
    result = write_eval(run["dir"], evaluate(agent, args.env_id, args.eval_episodes, args.seed, videos), args.seed)
    run["writer"].add_scalar("eval/mean_return", result["mean"], run["global_step"])
    close_files(run)
    return run["dir"]

def load_file(path, need):  # a checkpoint (need="checkpoint"), or a model or checkpoint (need="model")
    model, file = os.path.join(path, "model.pt"), path  # a run directory: its model if it has one, else its checkpoint
    if os.path.isdir(path):
        file = model if need == "model" and os.path.exists(model) else os.path.join(path, "checkpoint.pt")
    try:
        data = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as e:  # any way a file can fail to load (missing, truncated, not a torch file) is one error
        if need == "checkpoint" and not os.path.exists(file) and os.path.exists(os.path.join(path, "config.json")):
            fail(f"{path} has no checkpoint: it stopped before its first; remove it and start the run again")
        fail(f"cannot read {file} ({type(e).__name__}); pass a run directory or its checkpoint.pt / model.pt")
    ours = isinstance(data, dict) and data.get("format") == FORMAT  # and a checkpoint of this program and version:
    if not ours or need == "checkpoint" and ("optimizer" not in data or data.get("columns") != list(PROGRESS_COLUMNS)
                                             or "unsaved" not in data["envs"]):
        fail(f"{file} is not a {need} of this program and version; pass a run directory it wrote, or its {need}.pt")
    return {**data, "file": file}

def evaluate(agent, env_id, episodes, seed, video_dir=None):  # returns of u(x) = mu(x), videos to video_dir
    env = make_env(env_id, **({"render_mode": "rgb_array"} if video_dir else {}))
    env = gym.wrappers.RecordVideo(env, video_dir, lambda _: True, name_prefix=f"eval-seed{seed}",
                                   disable_logger=True) if video_dir else env
    low, high, returns, device = env.action_space.low, env.action_space.high, [], agent.obs_mean.device
    with torch.no_grad():
        for i in range(episodes):
            obs, _ = env.reset(seed=seed if i == 0 else None)  # seeded once: the episodes differ
            done, total = False, 0.0
            while not done:
                action = agent.mean(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()
                obs, reward, terminated, truncated, _ = env.step(np.clip(action, low, high))
                total, done = total + float(reward), terminated or truncated
            returns.append(total)
    env.close()
    return returns

def evaluate_saved(args):
    data = load_file(args.eval, need="model")
    saved, path = argparse.Namespace(**data["args"]), os.path.dirname(data["file"])
    check_machine(argparse.Namespace(**{**vars(args), "env_id": saved.env_id}))  # the renderer, for --capture-video
    space = make_env(saved.env_id)
    agent = Agent(space.observation_space.shape[0], space.action_space.shape[0], saved.norm_obs)
    agent.load_state_dict(data["agent"])
    videos = os.path.join(path, "videos") if args.capture_video else None
    with write_errors_in_one_line({"dir": path}, again="free space, then run the same command again"):
        return write_eval(path, evaluate(agent, saved.env_id, args.eval_episodes, args.seed, videos), args.seed)

def write_eval(run_dir, returns, seed):
    result = {"episodes": len(returns), "seed": seed, **{k: float(getattr(np, k)(returns)) for k in (
        "mean", "std", "min", "max")}, "returns": returns}
    save_file(os.path.join(run_dir, "eval.json"), json.dumps(result, indent=2).encode())
    print(f"deterministic eval over {len(returns)} episodes: {result['mean']:.2f} +- {result['std']:.2f} "
          f"(min {result['min']:.2f}, max {result['max']:.2f}); written to {run_dir}/eval.json")
    return result

if __name__ == "__main__":
    (evaluate_saved if (cli_args := parse_args()).eval else train)(cli_args)

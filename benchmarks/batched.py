"""Seed-batched hjbppo: K seeds of one configuration trained together in one process, each equal to
`hjbppo.py --seed k` up to float rounding.

    python benchmarks/batched.py --seeds 1 2 3 4 5 6 7 8 --run-dir DIR [any hjbppo.py training flag]

The K agents' parameters are stacked along a leading seed axis and trained with batched matmuls (torch.baddbmm), so
one minibatch step costs little more than one seed's; hjbppo.py's math (gaussian_logprob, compute_gae, hjb_residual,
the clipped objective, minibatch_loss, clip_gradients, mean_losses) runs unchanged on the [K, B, ...] tensors. Seed k
draws its initial weights, rollout noise and minibatch orders from its own torch.Generator, in the order and from
the stream of `hjbppo.py --seed k`, and its envs are seeded as hjbppo.py seeds them. Per seed: minibatch
permutations, advantage normalisation, the gradient clip (--clip-grad joint or apart); Adam is elementwise, so it is
per seed exactly.

Each seed writes DIR/seed<k>/ as hjbppo.py writes a run (config.json naming this engine, progress.csv, episodes.csv,
TensorBoard events, model.pt that `hjbppo.py --eval` reads, eval.json). Its timing columns are the batch's time
divided by K: the cost of one seed. The batch has one checkpoint, DIR/checkpoint_seeds<k1-k2-...>.pt (other batches
may share DIR); running the same command again resumes it (or, when every seed has eval.json, does nothing). A seed
whose loss becomes non-finite stops logging and is reported by seed; the others train on, and the exit status is 1.
"""
import argparse
import contextlib
import copy
import io
import json
import math
import os
import shlex
import signal
import sys
import threading
import time
import warnings
from collections import deque

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import hjbppo  # noqa: E402
import hjb_variants  # noqa: E402

FORMAT = "hjbppo-batched-3"
# The per-layer gradients are views into each group's [K, P] buffer (as hjbppo.make_optimizer's are into [P]); autograd
# accumulates into them in place all the same, and says so once per layer
warnings.filterwarnings("ignore", "grad and param do not obey the gradient layout contract")
UNSUPPORTED = ("seed", "run_name", "resume", "eval", "capture_video")
fail = hjbppo.fail  # its one line names the program run, batched.py here, hjbppo.py's own checks included


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], add_help=False, allow_abbrev=False)
    p.error = lambda message: fail(f"{message} (python benchmarks/batched.py --help lists the flags)")
    p.add_argument("--seeds", type=int, nargs="+", help="one agent per seed, trained together (required)")
    p.add_argument("--run-dir", help="the batch directory: DIR/seed<k>/ per seed, and the batch's checkpoint "
                   "DIR/checkpoint_seeds<k1-k2-...>.pt (required)")
    p.add_argument("--hjb-variant", choices=hjb_variants.VARIANTS, help="a research variant of the HJB term, on the "
                   "consistent form (benchmarks/hjb_variants.py; default: eq. (6)'s)")
    p.add_argument("-h", "--help", action="store_true")
    ours, rest = p.parse_known_args(argv)
    if ours.help:
        p.print_help()
        print("\nAny other flag is hjbppo.py's (python hjbppo.py --help), except "
              + ", ".join("--" + f.replace("_", "-") for f in UNSUPPORTED) + ".")
        raise SystemExit(0)
    if ours.seeds is None or ours.run_dir is None:  # checked after --help, which needs neither
        fail("give --seeds K1 K2 ... and --run-dir DIR (python benchmarks/batched.py --help)")
    if len(set(ours.seeds)) != len(ours.seeds):
        fail(f"--seeds {' '.join(map(str, ours.seeds))} repeats a seed; list each once")
    if "--track" in rest:  # W&B's sync_tensorboard mirrors one TensorBoard writer per process; a batch has K
        fail("--track mirrors one run per process to W&B, and a batch trains K runs in one; use hjbppo.py --track")
    for flag in UNSUPPORTED:
        if any(a == "--" + flag.replace("_", "-") or a.startswith("--" + flag.replace("_", "-") + "=") for a in rest):
            fail(f"--{flag.replace('_', '-')} is hjbppo.py's alone; use --seeds/--run-dir here, or hjbppo.py")
    seed_args = []
    for i, seed in enumerate(ours.seeds):  # hjbppo.py's own checks and one-line errors, per seed (--seed's range too)
        with contextlib.redirect_stdout(io.StringIO()) if i else contextlib.nullcontext():  # its notes once
            seed_args.append(hjbppo.parse_args([*rest, "--seed", str(seed), "--run-dir", ours.run_dir]))
    try:
        hjb_variants.check_args(ours.hjb_variant, seed_args)
    except ValueError as e:
        fail(str(e))
    return ours, seed_args


# ----------------------------------------------------------------------------- the stacked agent
def stack(tensors):
    return torch.stack([t.detach() for t in tensors])


class StackedAgent(nn.Module):
    """K hjbppo.Agent's in one: each Linear becomes weight [K, out, in], bias [K, out]; mean(x) and value(x) take
    x [K, B, obs_dim], and actor_logstd is [K, act_dim]: the interface that hjbppo.minibatch_loss uses."""

    def __init__(self, agents):
        super().__init__()
        self.norm_obs = agents[0].norm_obs
        for name in ("actor_mean", "critic"):
            layers = [[m for m in getattr(a, name) if isinstance(m, nn.Linear)] for a in agents]
            for i, per_seed in enumerate(zip(*layers)):
                self.register_parameter(f"{name}_w{i}", nn.Parameter(stack([m.weight for m in per_seed])))
                self.register_parameter(f"{name}_b{i}", nn.Parameter(stack([m.bias for m in per_seed])))
        self.actor_logstd = nn.Parameter(stack([a.actor_logstd for a in agents]))
        for name in ("obs_mean", "obs_var", "obs_count"):
            self.register_buffer(name, stack([getattr(a, name) for a in agents]))

    def layers(self, name):
        return [(getattr(self, f"{name}_w{i}"), getattr(self, f"{name}_b{i}")) for i in range(3)]

    def forward_mlp(self, name, x):
        if self.norm_obs:
            x = (x - self.obs_mean[:, None]) * torch.rsqrt(self.obs_var[:, None] + 1e-8)
        for i, (w, b) in enumerate(self.layers(name)):
            x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
            x = torch.tanh(x) if i < 2 else x
        return x

    def mean(self, x):
        return self.forward_mlp("actor_mean", x)

    def value(self, x):
        return self.forward_mlp("critic", x).squeeze(-1)

    def unstack(self, k, template):
        """Seed k as a hjbppo.Agent (for model.pt and the evaluation)."""
        agent = copy.deepcopy(template)
        with torch.no_grad():
            for name in ("actor_mean", "critic"):
                for layer, (w, b) in zip([m for m in getattr(agent, name) if isinstance(m, nn.Linear)],
                                         self.layers(name)):
                    layer.weight.copy_(w[k]), layer.bias.copy_(b[k])
            agent.actor_logstd.copy_(self.actor_logstd[k])
            for name in ("obs_mean", "obs_var", "obs_count"):
                getattr(agent, name).copy_(getattr(self, name)[k])
        return agent

    def numpy_mean(self):
        """mu(x) for x [K, N, obs_dim] in numpy: per seed the same arithmetic as hjbppo.numpy_policy_mean (numpy's
        stacked matmul runs each seed's product as the 2-D one), so a rollout acts bit for bit as hjbppo.py's."""
        layers = [(w.detach().cpu().numpy().transpose(0, 2, 1).copy(), b.detach().cpu().numpy()[:, None].copy())
                  for w, b in self.layers("actor_mean")]
        shift = self.obs_mean.cpu().numpy()[:, None].copy() if self.norm_obs else 0.0
        scale = torch.rsqrt(self.obs_var + 1e-8).cpu().numpy()[:, None] if self.norm_obs else 1.0
        return lambda x: hjbppo.numpy_mlp(x, layers, shift, scale)


def make_optimizer(agent, args):
    """hjbppo.make_optimizer's flat buffers, with a seed axis: per group one [K, P] parameter whose rows are the seeds,
    so the fused Adam and the per-seed clipping handle 2 tensors."""
    groups = []
    for params, lr in (([p for n, p in agent.named_parameters() if n.startswith("actor")], args.learning_rate),
                       ([p for n, p in agent.named_parameters() if n.startswith("critic")], args.critic_learning_rate)):
        K = params[0].shape[0]
        flat = nn.Parameter(torch.cat([p.detach().reshape(K, -1) for p in params], 1))
        flat.grad = torch.zeros_like(flat)
        for p, data, grad in zip(params, *(t.split([q[0].numel() for q in params], 1) for t in (flat.data, flat.grad))):
            p.data, p.grad = data.view_as(p), grad.view_as(p)
        groups.append({"params": [flat], "lr": lr})
    return torch.optim.Adam(groups, eps=1e-5, fused=agent.obs_mean.device.type in ("cpu", "cuda"))


# ----------------------------------------------------------------------------- one iteration, K seeds
def collect_rollouts(envs, agent, obs, eps, stop=None, variant=None):
    """hjbppo.collect_rollout for K seeds: one batched actor call per step, then each seed's envs step. obs [K, N, D],
    eps [K, T, N, A]. Returns the rollout (numpy [T, K, N, ...]), the next obs and each seed's finished episodes.
    variant: --hjb-variant's state (hjb_variants.engine_state); what it records of each step joins the rollout, which
    is the default's otherwise."""
    K, T, N, act_dim = eps.shape
    noise = (agent.actor_logstd.exp()[:, None, None] * eps).detach().cpu().numpy()
    policy_mean = agent.numpy_mean()
    space = envs[0]["envs"][0].action_space
    ro = {"obs": np.zeros((T, K, N, obs.shape[-1]), np.float32), "next_obs": np.zeros((T, K, N, obs.shape[-1]),
          np.float32), "actions": np.zeros((T, K, N, act_dim), np.float32), "rewards": np.zeros((T, K, N), np.float32),
          "terminations": np.zeros((T, K, N), bool), "truncations": np.zeros((T, K, N), bool)}
    episodes = [[] for _ in range(K)]
    for t in range(T):
        ro["obs"][t] = obs
        mean = policy_mean(ro["obs"][t])
        ro["actions"][t] = mean + noise[:, t]
        for k, env in enumerate(envs):
            actions = np.clip(ro["actions"][t, k], space.low, space.high)
            if variant:
                hjb_variants.record(variant, ro, t, k, env, actions, mean[k])
            obs[k], ro["next_obs"][t, k], ro["rewards"][t, k], ro["terminations"][t, k], ro["truncations"][t, k], \
                ended = hjbppo.step_envs(env, actions)
            episodes[k] += [((t + 1) * N, episodic_return, length) for episodic_return, length in ended]
        if stop is not None and stop.is_set():
            return None, obs, episodes
    return ro, obs, episodes


def compute_advantages(agent, ro, args):
    """hjbppo.compute_advantages for K seeds: a batch of [K, T * N, ...] tensors; GAE runs on [T, K * N] columns."""
    T, K, N = ro["rewards"].shape
    flat = {k: torch.from_numpy(ro[k]).to(args.device).transpose(0, 1).reshape(K, T * N, *ro[k].shape[3:])
            for k in ("obs", "next_obs", "actions", *hjb_variants.RECORDS) if k in ro}  # --hjb-variant's too
    rewards = torch.from_numpy(ro["rewards"])  # [T, K, N]
    with torch.no_grad():
        values = agent.value(flat["obs"]).cpu().reshape(K, T, N).transpose(0, 1)
        next_values = agent.value(flat["next_obs"]).cpu().reshape(K, T, N).transpose(0, 1)
        logprobs = hjbppo.gaussian_logprob(flat["actions"], agent.mean(flat["obs"]), agent.actor_logstd)
    advantages, returns = hjbppo.compute_gae(*(v.reshape(T, K * N) for v in (
        rewards, values, next_values, torch.from_numpy(ro["terminations"]), torch.from_numpy(ro["truncations"]))),
        args.gamma, args.gae_lambda)
    per_seed = {k: v.reshape(T, K, N).transpose(0, 1).reshape(K, T * N).to(args.device) for k, v in (
        ("advantages", advantages), ("returns", returns), ("values", values), ("rewards", rewards))}
    return {**flat, "logprobs": logprobs, **per_seed}


def update_networks(agent, optimizer, batch, perms, args):
    """hjbppo.update_networks for K seeds: perms [epochs, K, T * N]; each seed's gradients are clipped alone
    (hjbppo.clip_gradients on the [K, P] rows)."""
    K, batch_size = batch["advantages"].shape
    flat_params = [p for group in optimizer.param_groups for p in group["params"]]
    losses, new_logprobs = [], torch.zeros((len(perms), K, batch_size), device=args.device)
    rows = torch.arange(K, device=args.device)[:, None]
    loss_of = hjb_variants.minibatch_loss if getattr(args, "hjb_variant", None) else hjbppo.minibatch_loss
    for epoch, perm in enumerate(perms):
        shuffled = {k: v[rows, perm] for k, v in batch.items()}
        for start in range(0, batch_size, args.minibatch_size):
            mb = {k: v[:, start:start + args.minibatch_size] for k, v in shuffled.items()}
            loss, parts, new_logprob = loss_of(agent, mb, args)
            optimizer.zero_grad(set_to_none=False)
            loss.sum().backward()  # the seeds share no parameter: each gets its own gradient
            clipped = hjbppo.clip_gradients(flat_params, args.max_grad_norm, args.clip_grad)  # per seed
            optimizer.step()
            losses.append({**parts, **clipped})
            new_logprobs[epoch, rows, perm[:, start:start + args.minibatch_size]] = new_logprob.detach()
    if args.norm_obs:
        for k in range(K):
            agent.obs_mean[k], agent.obs_var[k], agent.obs_count[k] = hjbppo.update_running_moments(
                agent.obs_mean[k], agent.obs_var[k], agent.obs_count[k], batch["obs"][k])
    return {name: v.tolist() for name, v in hjbppo.mean_losses(losses).items()}, new_logprobs


# ----------------------------------------------------------------------------- the batch run
def train(ours, seed_args):
    if all(os.path.exists(os.path.join(seed_dir(ours, a.seed), "eval.json")) for a in seed_args):
        for a in seed_args:  # a flag that contradicts the finished runs is refused, as on a resume
            with open(os.path.join(seed_dir(ours, a.seed), "config.json")) as f:  # written whole, before eval.json
                check_flags(json.load(f)["args"], a, f.name)
        print(f"{ours.run_dir}: every seed has finished (eval.json); nothing to do")
        return [seed_dir(ours, a.seed) for a in seed_args]
    args = seed_args[0]
    torch.set_num_threads(args.torch_threads)
    K, T, N = len(seed_args), args.num_steps, args.num_envs
    envs = [hjbppo.make_envs(a) for a in seed_args]
    dt = args.dt or getattr(envs[0]["envs"][0].unwrapped, "dt", None)  # as hjbppo.train finds it
    if not dt:
        fail(f"{args.env_id} has no env.unwrapped.dt; pass its time step with --dt")
    for a in seed_args:
        a.dt = float(dt)
    first = envs[0]["envs"][0]
    obs_dim, act_dim = first.observation_space.shape[0], first.action_space.shape[0]
    agents, generators = [], []
    for a in seed_args:  # hjbppo.train's draws: seed, then the Agent's initial weights, from the global stream
        torch.manual_seed(a.seed)
        agents.append(hjbppo.Agent(obs_dim, act_dim, a.norm_obs))
        generators.append(torch.Generator().manual_seed(0))
        generators[-1].set_state(torch.get_rng_state())
    template = agents[0]
    agent = StackedAgent(agents).to(args.device)
    optimizer = make_optimizer(agent, args)
    variant = ours.hjb_variant and hjb_variants.engine_state(ours.hjb_variant, args.env_id, envs, ours.seeds)
    batch_run = open_batch(ours, seed_args, envs, agent, optimizer, generators, variant)
    runs, obs = batch_run["runs"], batch_run["obs"]
    failed = batch_run["failed"]
    with write_errors_in_one_line(batch_run, ours):
        while batch_run["update"] < batch_run["num_updates"] and not batch_run["stop"].is_set():
            t0 = time.time()
            eps = torch.stack([torch.randn((T, N, act_dim), generator=g) for g in generators]).to(args.device)
            if variant:
                hjb_variants.draw_second_actions(variant, agent.actor_logstd, (T, N, act_dim))
            rollout, obs, episodes = collect_rollouts(envs, agent, obs, eps, batch_run["stop"], variant)
            if rollout is None:
                break
            batch = compute_advantages(agent, rollout, args)
            rollout_s, t0 = time.time() - t0, time.time()
            perms = torch.stack([torch.stack([torch.randperm(T * N, generator=g) for g in generators])
                                 for _ in range(args.update_epochs)]).to(args.device)
            losses, new_logprobs = update_networks(agent, optimizer, batch, perms, args)
            update_s = time.time() - t0
            batch_run["update"], batch_run["global_step"] = batch_run["update"] + 1, batch_run["global_step"] + T * N
            for k, (run, a) in enumerate(zip(runs, seed_args)):
                run["update"], run["global_step"] = batch_run["update"], batch_run["global_step"]
                if a.seed in failed:
                    continue
                seed_losses = {name: v[k] for name, v in losses.items()}
                hjbppo.log_update(run, a, {n: v[k] for n, v in batch.items()}, episodes[k],
                                  {**seed_losses, **hjb_variants.columns(variant, rollout, k, seed_losses, a.dt)},
                                  new_logprobs[:, k], hjbppo.gaussian_entropy(agent.actor_logstd[k]).item(),
                                  optimizer.param_groups[0]["lr"], rollout_s / K, update_s / K)
                if not all(math.isfinite(v) for v in seed_losses.values()):
                    failed[a.seed] = f"a loss became non-finite at update {run['update']} ({seed_losses}); logs in " \
                                     f"{run['dir']}"
                    print(f"seed {a.seed}: {failed[a.seed]}; the other seeds go on", file=sys.stderr)
            if len(failed) == K:
                break
            batch_run["boundary"] = boundary_state(batch_run, generators, obs)  # the failed seeds among it
            if (args.checkpoint_every and batch_run["update"] % args.checkpoint_every == 0) or \
                    batch_run["update"] == batch_run["num_updates"]:
                checkpoint(batch_run, ours, seed_args)
        return close_batch(batch_run, ours, seed_args, agent, template, failed)


def open_batch(ours, seed_args, envs, agent, optimizer, generators, variant=None):
    """Per seed the run dict, directory and logs of hjbppo.open_run; one checkpoint and one signal handler for all."""
    args = seed_args[0]
    path = checkpoint_path(ours.run_dir, ours.seeds)
    batch_run = {"update": 0, "global_step": 0, "num_updates": args.total_timesteps // (args.num_steps * args.num_envs),
                 "stop": threading.Event(), "agent": agent, "optimizer": optimizer, "runs": [], "failed": {},
                 "second_generators": variant["generators"] if variant else []}
    resuming = os.path.exists(path)
    for a in seed_args:  # the refusals first, before anything is created or locked: a refused batch writes nothing
        if not resuming and os.path.exists(seed_dir(ours, a.seed)):
            fail(f"{seed_dir(ours, a.seed)} exists but {path} does not; pick another --run-dir or remove it")
    ckpt = load_checkpoint(path, ours, seed_args) if resuming else None  # its checks; loaded again under the lock
    if not os.path.isdir(ours.run_dir):
        hjbppo.make_run_dir(ours.run_dir, "--run-dir")
    batch_run["lock"] = hjbppo.lock_run_dir(ours.run_dir, os.path.basename(path)[:-3] + ".lock")
    if resuming:
        ckpt = load_checkpoint(path, ours, seed_args)
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        batch_run.update(update=ckpt["update"], global_step=ckpt["global_step"], failed=ckpt["failed"])
        for g, state in zip([*generators, *batch_run["second_generators"]],
                            [*ckpt["generators"], *ckpt.get("second_generators", [])], strict=True):
            g.set_state(state)
        batch_run["obs"] = np.stack([hjbppo.restore_envs(e, state, a.seed + ckpt["global_step"])
                                     for e, state, a in zip(envs, ckpt["envs"], seed_args)])
        print(f"resuming {ours.run_dir} at update {ckpt['update']}, step {ckpt['global_step']}")
    else:
        batch_run["obs"] = np.stack([hjbppo.reset_envs(e, a.seed) for e, a in zip(envs, seed_args)])
    for k, (a, env) in enumerate(zip(seed_args, envs)):
        run = {"update": batch_run["update"], "global_step": batch_run["global_step"], "dir": seed_dir(ours, a.seed),
               "num_updates": batch_run["num_updates"], "recent_returns": deque(maxlen=50), "envs": env,
               "columns": (*hjbppo.PROGRESS_COLUMNS, *hjb_variants.COLUMNS.get(ours.hjb_variant, ()))}
        if ckpt:
            run["recent_returns"].extend(ckpt["recent_returns"][k])
        else:
            hjbppo.make_run_dir(run["dir"], "--run-dir")
        run["lock"] = hjbppo.lock_run_dir(run["dir"])  # also against hjbppo.py and other batches
        batch_run["runs"].append(run)
    for run, a in zip(batch_run["runs"], seed_args):  # every seed's lock held: now the writes
        with write_errors_in_one_line(batch_run, ours):  # config.json and the logs' first writes
            hjbppo.open_logs(run, a, {"name": "benchmarks/batched.py", "seeds": ours.seeds}, resumed=ckpt is not None)
    hjbppo.stop_on_signals(batch_run, "this step")  # the first signal stops after this step, a second at once
    batch_run["boundary"] = boundary_state(batch_run, generators, batch_run["obs"])
    return batch_run


@contextlib.contextmanager
def write_errors_in_one_line(batch_run, ours):
    """As hjbppo.write_errors_in_one_line, for the batch: one line, the last checkpoint intact, what to run next."""
    try:
        yield
    except OSError as e:
        for run in batch_run["runs"]:
            hjbppo.close_files(run, after_error=True)
        again = shlex.join([sys.executable, os.path.relpath(__file__), *sys.argv[1:]])
        again = f"once that is fixed, the same command resumes: {again}" if os.path.exists(checkpoint_path(
            ours.run_dir, ours.seeds)) else f"no checkpoint yet: remove the seed directories in {ours.run_dir}, rerun"
        fail(f"cannot write {e.filename or 'the logs'} ({e.strerror or e}); {again}", code=1)


def checkpoint_path(run_dir, seeds):
    """One per batch, named by its seeds: batches of other seeds may share the directory."""
    return os.path.join(run_dir, f"checkpoint_seeds{'-'.join(map(str, seeds))}.pt")


def seed_dir(ours, seed):
    return os.path.join(ours.run_dir, f"seed{seed}")


def boundary_state(batch_run, generators, obs):  # what hjbppo.checkpoint holds, per seed: its generator and its envs
    runs = batch_run["runs"]
    return {"update": batch_run["update"], "global_step": batch_run["global_step"],
            "generators": [g.get_state() for g in generators],
            **({"second_generators": [g.get_state() for g in sg]} if (sg := batch_run["second_generators"]) else {}),
            "recent_returns": [list(r["recent_returns"]) for r in runs],
            "envs": [hjbppo.envs_state(r["envs"], o) for r, o in zip(runs, obs)], "failed": dict(batch_run["failed"])}


def checkpoint(batch_run, ours, seed_args):
    hjbppo.save_file(checkpoint_path(ours.run_dir, ours.seeds), {
        "format": FORMAT, "seeds": ours.seeds, "args": [vars(a) for a in seed_args],
        "agent": batch_run["agent"].state_dict(), "optimizer": batch_run["optimizer"].state_dict(),
        **batch_run["boundary"]})


def load_checkpoint(path, ours, seed_args):
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, or not a torch file
        fail(f"cannot read {path} ({type(e).__name__}); remove it to start the batch over")
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:  # another program's, or an earlier batched.py's
        fail(f"{path} is not a checkpoint of this batched.py; resume it with the program that wrote it, or remove it")
    if ckpt["seeds"] != ours.seeds:
        fail(f"{path} holds seeds {ckpt['seeds']}, not {ours.seeds}; pass --seeds {' '.join(map(str, ckpt['seeds']))}")
    for saved, a in zip(ckpt["args"], seed_args):
        check_flags(saved, a, "the checkpoint")
    return ckpt


def check_flags(saved, a, where):
    """A seed's flags against those it was trained with (where: the checkpoint, or a finished seed's config.json)."""
    for k in sorted(set(vars(a)) | set(saved)):  # --hjb-variant is in one of them only where it is given
        if k not in ("total_timesteps", "dt", "run_dir") and saved.get(k) != (v := getattr(a, k, None)):  # it may move
            fail(f"--{k.replace('_', '-')} {v} contradicts {where}'s {saved.get(k)}; pass the batch's flags")


def close_batch(batch_run, ours, seed_args, agent, template, failed):
    """hjbppo.close_run per seed: model.pt and eval.json; after a signal, the checkpoint and the resume command."""
    runs = batch_run["runs"]
    if batch_run["stop"].is_set():
        checkpoint(batch_run, ours, seed_args)  # then exit 128 + n even if a signal lands in Python's shutdown
        signal.signal(signal.SIGINT, signal.SIG_IGN), signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for run in runs:
            hjbppo.close_files(run)
        resume = shlex.join([sys.executable, os.path.relpath(__file__), *sys.argv[1:]])
        print(f"interrupted at update {batch_run['update']}/{batch_run['num_updates']}; checkpoint in "
              f"{checkpoint_path(ours.run_dir, ours.seeds)}\nresume with the same command: {resume}", file=sys.stderr)
        raise SystemExit(128 + batch_run["signal"])
    for k, (run, a) in enumerate(zip(runs, seed_args)):
        if a.seed not in failed:
            seed_agent = agent.unstack(k, template).cpu()
            if a.save_model:
                hjbppo.save_file(os.path.join(run["dir"], "model.pt"),
                                 {"format": hjbppo.FORMAT, "args": vars(a), "agent": seed_agent.state_dict()})
            returns = hjbppo.evaluate(seed_agent, a.env_id, a.eval_episodes, a.seed)
            result = hjbppo.write_eval(run["dir"], returns, a.seed)
            run["writer"].add_scalar("eval/mean_return", result["mean"], run["global_step"])
            print(f"seed {a.seed}: deterministic eval over {result['episodes']} episodes: {result['mean']:.2f} +- "
                  f"{result['std']:.2f}; results in {run['dir']}")
        hjbppo.close_files(run)
    for signum, previous in zip((signal.SIGINT, signal.SIGTERM), batch_run["previous_handlers"]):
        signal.signal(signum, previous)
    for seed, why in failed.items():
        print(f"batched.py: error: seed {seed}: {why}; lower --learning-rate or --lambda-hjb", file=sys.stderr)
    if failed:
        raise SystemExit(1)
    return [run["dir"] for run in runs]


if __name__ == "__main__":
    train(*parse_args())

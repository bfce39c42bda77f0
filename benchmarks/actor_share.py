"""How much of the one joint gradient clip is left to the actor, at the first minibatch of a run.

hjbppo.py clips actor and critic gradients together to a norm of 0.5 (SB3's rule; README, "Differences from the
paper", item 7). The HJB term makes the critic's gradient large, so the clip scales the actor's gradient down with
it. Adam divides by the root mean square of past gradients, so a constant scale alone would not change its step;
but where the clipped gradient falls far below Adam's eps (1e-5), the step shrinks in proportion to it. Per task
and variant this prints both gradient norms, the clip's scale and the clipped actor gradient's root mean square,
at seed k's initial networks on its first rollout: the state every run of that seed starts from.

    python benchmarks/actor_share.py --env-ids HumanoidStandup-v4 HalfCheetah-v4
"""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import hjbppo  # noqa: E402

VARIANTS = {"ppo": ["--lambda-hjb", "0"], "hjbppo": [], "hjbppo-consistent": ["--hjb-form", "consistent"]}


def first_minibatch_gradients(env_id, variant, seed):
    """The agent, its .grad holding the first minibatch loss's gradient as update_networks takes it, and the args."""
    args = hjbppo.check_args(hjbppo.parse_args(["--env-id", env_id, "--seed", str(seed), *VARIANTS[variant]]))
    envs = hjbppo.make_envs(args)
    args.dt = float(envs["envs"][0].unwrapped.dt)
    torch.manual_seed(seed), np.random.seed(seed)  # as train(): the same initial networks and first noise
    act_dim = envs["envs"][0].action_space.shape[0]
    agent = hjbppo.Agent(envs["envs"][0].observation_space.shape[0], act_dim, args.norm_obs)
    obs = hjbppo.reset_envs(envs, seed)
    eps = torch.randn((args.num_steps, args.num_envs, act_dim))
    rollout, _, _ = hjbppo.collect_rollout(envs, agent, obs, eps)
    for env in envs["envs"]:
        env.close()
    batch = hjbppo.compute_advantages(agent, rollout, args)
    loss, _, _ = hjbppo.minibatch_loss(agent, {k: v[:args.minibatch_size] for k, v in batch.items()}, args)
    loss.backward()
    return agent, args


def actor_share(agent, max_grad_norm):
    """Both gradient norms before the joint clip, its scale, and the actor gradient's root mean square after it."""
    actor = [p for name, p in agent.named_parameters() if not name.startswith("critic")]
    critic = [p for name, p in agent.named_parameters() if name.startswith("critic")]
    norm_actor, norm_critic = (torch.linalg.vector_norm(torch.cat([p.grad.reshape(-1) for p in ps])).item()
                               for ps in (actor, critic))
    scale = min(1.0, max_grad_norm / float(np.hypot(norm_actor, norm_critic)))
    n_actor = sum(p.numel() for p in actor)
    return {"grad_actor": norm_actor, "grad_critic": norm_critic, "clip_scale": scale,
            "clipped_actor_rms": scale * norm_actor / n_actor ** 0.5}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env-ids", nargs="+", default=list(hjbppo.PAPER_LAMBDA_HJB))
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    print("| task | variant | lambda | actor gradient | critic gradient | clip scale | clipped actor rms |")
    print("|---|---|---|---|---|---|---|")
    for env_id in args.env_ids:
        for variant in VARIANTS:
            agent, run_args = first_minibatch_gradients(env_id, variant, args.seed)
            r = actor_share(agent, run_args.max_grad_norm)
            lam = 0 if variant == "ppo" else hjbppo.PAPER_LAMBDA_HJB[env_id]
            print(f"| {env_id} | {variant} | {lam:g} | {r['grad_actor']:.3g} | {r['grad_critic']:.3g} | "
                  f"{r['clip_scale']:.2g} | {r['clipped_actor_rms']:.2g} |", flush=True)


if __name__ == "__main__":
    main()

"""What the online phase's data asks of the actor: L_BC of a finished AirPods run's actor on its own
exploratory rollouts, against L_BC on the demonstrations.

    python -m tools.online_data_check runs/RUN [--phase flowdpg_offline] [--episodes 16] [--n 2048]
                                [--seed 0] [--obs-clip Z]
    python -m tools.online_data_check runs/RUN --d-on [--z 10]

--d-on reads the D_on that a finished online phase kept (ckpt_<method>_online.pt) and prints, for
the rows of its successful and of its failed episodes, the share whose state has some z-score
|z| > --z, and the observation entries (airpods_env.OBS_LAYOUT) most often beyond it.

The online phase of Algorithm alg:main trains the actor on 1:1 batches of D_off and D_on, and on
AirPods L_BC on those batches is several times its offline value (docs/experiments.md). One
candidate cause: with execute < H (the preset runs 5 of each 10-step chunk), every stored D_on chunk
a_{t:t+H} is stitched from two or more sampled chunks, so it is no sample of the flow.
This measures it. The rollouts are the online phase's own (the deployed EMA actor, x0 ~ N(0, I) as
in `rollouts.make_policy(explore=True)`), once with the run's execute and once executing whole
chunks (execute = H); their chunks (`data.chunk_episodes`, one per step) are split into windows that
start where the policy re-planned (t mod execute = 0) and the others. With execute = H an aligned
window is exactly one sampled chunk. L_BC = ||v(x_t, t, s) - u_t||^2 (flowdpg.py) of the trained
actor (the checkpoint's raw weights, which the losses train), at fixed x0, t draws per row. Each row
also gives the median over chunks, and the share of chunks whose state has an observation z-score
|z| > 10 somewhere (data.Normalizer; the demonstrations' largest is printed first). --obs-clip Z
rolls out and scores with the z-scores clipped to [-Z, Z] (train.py's --obs-clip) instead of the
run's own setting.
"""
import argparse
import dataclasses
import sys
from types import SimpleNamespace

import numpy as np
import torch

import airpods_env  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from checkpoints import load_d_on, load_run
from data import chunk_episodes, env_spec, offline_demos
from flowdpg import flow_terms, sq_norm
from rollouts import make_policy, rollout


@torch.no_grad()
def bc_loss(actor, norm, chunks, idx, seed):
    """L_BC over the chunks idx (fixed x0, t draws from seed): mean, its standard error, median, and
    the share of chunks whose state has some unclipped z-score |z| > 10."""
    s = torch.as_tensor(norm.obs(chunks["obs"][idx]), dtype=torch.float32)
    x1 = torch.as_tensor(norm.act(chunks["actions"][idx]), dtype=torch.float32)
    f = flow_terms(actor, s, x1, generator=torch.Generator().manual_seed(seed))
    per = sq_norm(f["v_t"] - f["u_t"]).numpy()
    far = float((np.abs(norm.z(chunks["obs"][idx])).max(1) > 10).mean())
    return float(per.mean()), float(per.std() / np.sqrt(len(per))), float(np.median(per)), far


def window_starts(episodes):
    """The step t within its episode of every chunk chunk_episodes makes, in its order."""
    return np.concatenate([np.arange(len(e["actions"])) for e in episodes])


def far_shares(z, ok, z_max):
    """{group: (share of rows with some |z| > z_max, (D,) share per entry)} over the rows of
    successful episodes (ok), of failed ones and of all; z (N, D) absolute z-scores."""
    out = {}
    for name, rows in (("successful episodes", ok), ("failed episodes", ~ok), ("all", ok | ~ok)):
        far = z[rows] > z_max
        out[name] = ((float(far.any(1).mean()), far.mean(0)) if rows.any()
                     else (float("nan"), np.zeros(z.shape[1])))
    return out


def d_on_far_states(run, z_max):
    """--d-on: the far-out states of a finished online phase's D_on, by episode outcome."""
    cfg, norm = load_run(run, "flowdpg_offline")[:2]
    buf = load_d_on(run, cfg)
    z, ok = buf["s"].abs().numpy(), buf["ep_success"].numpy() > 0.5
    names = [f"{k}[{i - a}]" for k, (a, b) in airpods_env.OBS_LAYOUT.items() for i in range(a, b)]
    note = f" (z-scores clipped at {norm.clip:g})" if norm.clip > 0 else ""
    print(f"{run}: D_on holds {len(z)} chunks, {ok.mean():.0%} of them from successful episodes"
          f"{note}; the share of chunks whose state has some |z| > {z_max:g}:")
    for name, (share, per) in far_shares(z, ok, z_max).items():
        top = [i for i in np.argsort(-per)[:6] if per[i] > 0 and i < len(names)]
        print(f"    {name:20s} {share:6.1%}   most often: "
              + (", ".join(f"{names[i]} {per[i]:.1%}" for i in top) or "-"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run")
    p.add_argument("--phase", default="flowdpg_offline")
    p.add_argument("--episodes", type=int, default=16,
                   help="exploratory rollouts per execute length")
    p.add_argument("--n", type=int, default=2048,
                   help="chunks per row (a random subset where there are more)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--obs-clip", type=float, default=None,
                   help="clip observation z-scores (default: the run's)")
    p.add_argument("--d-on", action="store_true",
                   help="only: the far-out states of the run's finished online phase's D_on")
    p.add_argument("--z", type=float, default=10.0, help="with --d-on: the z-score called far")
    args = p.parse_args(argv)
    if args.d_on:
        try:
            d_on_far_states(args.run, args.z)
        except ValueError as e:
            print(f"online_data_check.py: error: {e}", file=sys.stderr)
            sys.exit(2)
        return
    if args.episodes <= 0 or args.n <= 0 or (args.obs_clip is not None and not args.obs_clip >= 0):
        p.error("--episodes and --n must be positive, --obs-clip >= 0")
    try:
        cfg, norm, ema, raw, _ = load_run(args.run, args.phase)
    except ValueError as e:
        print(f"online_data_check.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    actor = raw if raw is not None else ema
    if args.obs_clip is not None:
        norm = dataclasses.replace(norm, clip=args.obs_clip)
    spec = env_spec(cfg)
    rng = np.random.default_rng(args.seed)
    pick = lambda idx: idx if len(idx) <= args.n else rng.choice(idx, args.n, replace=False)
    demos = offline_demos(cfg)
    off = chunk_episodes(demos, cfg.horizon, spec["time_in_obs"])
    z_demo = np.abs(norm.z(off["obs"])).max()
    rows = [("D_off (demonstrations)", "all",
             *bc_loss(actor, norm, off, pick(np.arange(len(off["obs"]))), args.seed), "-")]
    for exe in dict.fromkeys([cfg.execute or cfg.horizon, cfg.horizon]):
        c = SimpleNamespace(**{**vars(cfg), "execute": exe})
        pol = make_policy(ema, norm, c, torch.Generator().manual_seed(args.seed), explore=True)
        episodes = rollout(spec, pol,
                           [7_000_000 + args.seed * 1000 + i for i in range(args.episodes)])
        ch, t = chunk_episodes(episodes, cfg.horizon, spec["time_in_obs"]), window_starts(episodes)
        succ = f"{np.mean([e['success'] for e in episodes]):.0%}"
        for name, mask in (("re-planning starts (t mod execute = 0)", t % exe == 0),
                           ("other starts", t % exe != 0)):
            if mask.any():
                rows.append((f"D_on, execute {exe} of H {cfg.horizon}", name,
                             *bc_loss(actor, norm, ch, pick(np.flatnonzero(mask)), args.seed),
                             succ))
        print(f"[rollouts] execute {exe}: {len(episodes)} episodes, {len(ch['obs'])} chunks, "
              f"success {succ}", flush=True)
    print(f"\n{args.run} ({args.phase}), observation clip {norm.clip:g} (0: off): "
          f"L_BC of the trained actor over up to {args.n} chunks per row; "
          f"the demonstrations' largest |z| is {z_demo:.1f}\n")
    print("| data | windows | L_BC mean | ± | median | states with some \\|z\\| > 10 | "
          "rollout success |\n"
          "|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.0%} | {r[6]} |")


if __name__ == "__main__":
    main()

"""Critic checks of a finished AirPods run: does the critic carry what FlowDPG's shift needs?

    python -m tools.airpods_critic_check runs/RUN [--phase flowdpg_offline] [--held-out 60]
        [--n 2048] [--rollouts 16]
    python -m tools.airpods_critic_check runs/RUN --steer 0 0.01 [--steer-dims right-xyz]
        [--steer-actor bc_offline]

On held-out demonstrations (--held-out N episodes of the run's demonstrator on seeds the critic was
not trained on; --held-out 0: the run's own D_off, replayed and checked action for action), their
chunks (o_t, x1 = a_{t:t+H}), all of them for (a), a fixed random subset of --n for (b)-(d), with
the run's saved twin critics Q_phi1, Q_phi2 (iql.py), V_psi, the deployed (EMA) actor, the trained
actor of ckpt_<phase>.pt where it is kept, and the normaliser, it prints:
  (a) the advantage A = min_i Q_phi_i(s, x1) - V_psi(s), which ranks chunks at a state (Q alone also
      ranks the states they start from), and Q for comparison:
      - within each stage, the AUC P(A_better > A_worse) of the "better" operator's chunks over the
        "worse" one's (--demonstrators mixed; airpods_scripted.OPERATORS);
      - per sub-task (pod grasps and insertions), the AUC of the chunks of attempts that succeeded
        over those of attempts that were backed off and retried, from the demonstrator's attempt
        counters.
  (a') with --rollouts N: the same question on the run's own policy, N episodes (x0 = 0): its chunks
      in the insertion stages, good if the episode later gets past that stage, failed if it never
      does.
  (b) Eq. (project) a_hat = x_t + (1 - t) v(x_t, t, s) at random t: |Q(s, a_hat) - Q(s, x1)|, and
      with Eq. (qgrad) g = grad_a Q(s, a_hat), Eq. (adaptive) Delta = alpha ||u_t|| g /
      (||g|| + eps): Q(s, a_hat + Delta) - Q(s, a_hat) (does the shift raise Q by the critic's own
      measure?), against the spread of Q over the data and over 8 x0 draws per state; also for the
      deployed chunk (ODE from x0 = 0).
  (c) flowdpg.update_direction_cosine: the cosine between the FlowDPG update
      (Eq. flowdpg_grad_recap) and the BPTT-DPG gradient (Eq. vanilla_dpg, App. A) under q_fn = min
      of the twin critics, as train.py uses.
  (d) on held-pod states of the insertion stages: the cosine between grad_a Q (summed over the
      chunk, right arm x, y, z, in metres of commanded motion) and the pod-to-pocket vector (xy and
      xyz) that the sim knows, the direction of progress; and, in the stages in which the left arm
      only holds the case (open case to close case), the share of ||grad_a Q||^2 on the left arm's
      yaw, on which no outcome there depends (1 / 10 of the action entries).
  (e) with --steer C [C ...]: does grad_a Q help at the states the policy visits?  The deployed
      policy is evaluated (--steer-episodes, the run's evaluation seeds) with every sampled chunk a
      shifted along the critic's gradient, a + Delta, Delta = C ||a - x0|| g / (||g|| + eps),
      g = grad_a min_i Q(s, a): Eq. (adaptive)'s shift with u = a - x0, applied at deployment
      instead of distilled.  C = 0 is the run's own policy.  --steer-dims right-xyz (left-xyz,
      grippers) shifts only those action entries; --steer-actor bc_offline steers the run's BC
      policy with the --phase critic instead (--steer-actor-run: that phase of another run of the
      same data, e.g. a BC policy steered by a critic trained in a separate run); --steer-random
      shifts each chunk by the same norm along a random direction (g ~ N(0, I)), the control that
      tells a helpful or harmful gradient from a policy that any small shift hurts.  This is a
      diagnostic of the critic, not a method: FlowDPG's policy stays a pure ODE solve.
  (e') with --steer and --refit N: the steering critic is a fresh value head instead, trained N
      critic-only updates (train.update, Eqs. (vloss)-(qloss)) on D_off as the run built it
      (SARM's rewards, the run's normaliser) and, at the run's --online-ratio, the D_on that its
      online phase kept; --critic-set FIELD=VALUE changes a critic setting (REFIT_FIELDS: the
      LayerNorm ensemble, dropout, action noise, tau, ...; online_ratio=0: D_off alone).  A
      critic's settings are screened this way in minutes, without training an actor on them.
"""
import argparse
import dataclasses
import sys
from types import SimpleNamespace

import numpy as np
import torch

import airpods_env  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from airpods_env import DPOS_SCALE, STAGE_NAMES, AirPodsEnv
from airpods_scripted import DemoNoise, draw_operator, run_demo
from checkpoints import load_d_on, load_run
from config import CRITIC_FIELDS, Config, flowdpg_cfg
from critic_refit import refit_critic
from data import (
    airpods_episode,
    chunk_episodes,
    env_spec,
    offline_demos,
    operator_mix,
)
from dit import sample_actions
from flowdpg import (
    adaptive_shift,
    flow_terms,
    project_clean_action,
    q_gradient,
    update_direction_cosine,
)
from rollouts import evaluate, make_policy, rollout

KEYS = ("grasp_pod_R", "insert_R", "grasp_pod_L", "insert_L")  # attempt counters labelled in (a)
HELD_OUT_SEED0 = 1_000_000  # env seeds of the held-out demonstrations: D_off uses 0 .. n_demos - 1


def labelled_demos(cfg, seeds, check=None):
    """The run's demonstrator (airpods_scripted: the expert, or an operator drawn per seed with the
    run's mix) on the given env seeds, as D_off's episodes are made.  Returns (episodes, labels,
    vecs): episodes as data.offline_demos gives them (with the run's observation, and "operator");
    per step (N, 3): the attempt running (index into KEYS, -1 for other sub-tasks), whether it was
    good (insertion: the pod entered, its _ok counter rose during the attempt; pod grasp: the pod is
    held at the attempt's end) and the attempt's serial number; and (N, 3), while the right arm
    holds a pod, the pod-to-pocket vector (m, world frame; NaN otherwise).  check: D_off's episodes
    for these seeds, which the actions must reproduce."""
    env, episodes, labels, vecs, serial = AirPodsEnv(task=cfg.task), [], [], [], 0
    mixed = getattr(cfg, "demonstrators", "expert") == "mixed"
    mix = operator_mix(cfg)
    for e, seed in enumerate(seeds):
        op = draw_operator(seed, mix) if mixed else None
        seg, held, ok, vec, last, prev = [], [], [], [], None, {}

        def before_step(env, a, stats):
            nonlocal last, prev
            for k, c in stats.items():  # the attempt counter incremented last is the running one
                if not k.endswith("_ok") and c != prev.get(k, 0):
                    last = (k, c)
            prev = dict(stats)
            seg.append(last)
            ok.append((stats.get("insert_R_ok", 0), stats.get("insert_L_ok", 0)))
            pod = env.held(1)
            held.append(pod)
            vec.append(env.slot_world(pod[-1])[0] - env.body_pose(pod)[0]
                       if pod in ("pod_R", "pod_L") else np.full(3, np.nan))

        r = run_demo(env, int(seed), DemoNoise.scaled(cfg.demo_noise), operator=op,
                     before_step=before_step)
        if check is not None and not np.array_equal(r["actions"], check[e]["actions"]):
            raise ValueError(f"replay of demonstration {e} departs from the dataset: regenerate it")
        episodes.append(airpods_episode(r["obs"], r["actions"], r["stages"], r["next_stages"],
                                        r["success"], r["operator"], cfg.obs))
        n = len(seg)
        lab, start = np.full((n, 3), -1, np.int64), 0
        for i in range(1, n + 1):
            if i == n or seg[i] != seg[start]:
                k = None if seg[start] is None else seg[start][0]
                if k in KEYS:
                    if k.startswith("insert"):
                        col = 0 if k == "insert_R" else 1
                        good = ok[i - 1][col] > (ok[start - 1][col] if start > 0 else 0)
                    else:
                        good = held[i - 1] == "pod_" + k[-1]
                    lab[start:i] = (KEYS.index(k), int(good), serial)
                    serial += 1
                start = i
        labels.append(lab)
        vecs.append(np.asarray(vec))
    return episodes, np.concatenate(labels), np.concatenate(vecs)


def policy_attempts(cfg, norm, actor, head, n, seed):
    """(a') The run's own deployed policy (x0 = 0), n fresh episodes: its chunks (executed actions,
    as D_on stores them) in the insertion stages z = 3 (R pod) and z = 5 (L pod); good if the
    episode later gets past that stage, failed if it never does.  Prints the chunk counts, mean Q
    and the AUC, over all chunks of the stage and over those of its first 20 steps (before a stuck
    pod is plain to see)."""
    spec = env_spec(cfg)
    episodes = rollout(spec, make_policy(actor, norm, cfg, torch.Generator().manual_seed(seed)),
                       [20_000_000 + 1000 * seed + i for i in range(n)])
    print(f"(a') policy rollouts (x0 = {'0' if cfg.x0_zero else 'N(0, I)'}), {n} episodes, success "
          f"{np.mean([e['success'] for e in episodes]):.0%}: stage | episodes good / failed | "
          f"chunks good / failed | mean Q good / failed | AUC | AUC first 20 steps")
    for z in (3, 5):
        out = {1: [], 0: []}, {1: [], 0: []}
        n_ep = {1: 0, 0: 0}
        for e in episodes:
            idx = np.flatnonzero(e["stage"][:-1] == z)
            if not len(idx):
                continue
            good = int(e["stage"][idx[-1]:].max() > z)
            n_ep[good] += 1
            ch = chunk_episodes([e], cfg.horizon, False)
            with torch.no_grad():
                q = head.q_min(torch.as_tensor(norm.obs(ch["obs"][idx]), dtype=torch.float32),
                               torch.as_tensor(norm.act(ch["actions"][idx]),
                                               dtype=torch.float32)).numpy()
            out[0][good].append(q)
            out[1][good].append(q[:20])
        cat = lambda l: np.concatenate(l) if l else np.zeros(0)
        (ga, fa), (g20, f20) = ((cat(o[1]), cat(o[0])) for o in out)
        mq = lambda x: x.mean() if len(x) else float("nan")
        print(f"    {STAGE_NAMES[z]:12s} | {n_ep[1]} / {n_ep[0]} | {len(ga)} / {len(fa)} | "
              f"{mq(ga):.3f} / {mq(fa):.3f} | {auc(ga, fa):.3f} | {auc(g20, f20):.3f}")


def steered_sampler(actor, head, ode_steps, c, eps, dims=None, random_gen=None):
    """(e) The deployed chunk shifted along the critic's action gradient: sampler(s, x0) ->
    a + Delta with Delta = c ||a - x0|| g / (||g|| + eps) (flowdpg.adaptive_shift), g =
    grad_a min_i Q(s, a) restricted to the action entries dims (None: all).  c = 0 returns the ODE
    solve unchanged.  random_gen (a torch.Generator): g ~ N(0, I) from it instead, the same shift's
    size in a random direction."""
    def sampler(s, x0):
        with torch.no_grad():
            a = sample_actions(actor, s, ode_steps, x0=x0)
        if c == 0:
            return a
        if random_gen is not None:
            g = torch.randn(a.shape, generator=random_gen, dtype=a.dtype).to(a.device)
        else:
            g = q_gradient(lambda s_, a_: head.q_min(s_, a_), s, a)
        if dims is not None:
            keep = torch.zeros(a.shape[-1], dtype=a.dtype, device=a.device)
            keep[list(dims)] = 1
            g = g * keep
        return a + adaptive_shift(g, a - x0, c, eps, True)
    return sampler


# action entries (airpods_env: left arm dx, dy, dz, dyaw, grip, then the right arm's)
STEER_DIMS = {"all": None, "right-xyz": (5, 6, 7), "left-xyz": (0, 1, 2), "grippers": (4, 9)}


def steer_table(cfg, norm, actor, head, cs, n, dims, random_dir=False):
    """(e) Overall, Avg and per-stage success of the deployed policy with its chunks steered by c,
    for each c (random_dir: along random directions instead of grad_a Q)."""
    spec = env_spec(cfg)
    print(f"(e) deployment steered along {'random directions' if random_dir else 'grad_a Q'} "
          f"({dims} action entries), {n} episodes each, the run's evaluation seeds: "
          f"c | Overall | Avg | {' | '.join(spec['stage_names'])}")
    out = {}
    for c in cs:
        gen = torch.Generator().manual_seed(cfg.seed + 4242) if random_dir else None
        sampler = steered_sampler(actor, head, cfg.ode_steps, c, cfg.eps, STEER_DIMS[dims], gen)
        res, _ = evaluate(spec, make_policy(
            actor, norm, cfg, torch.Generator().manual_seed(cfg.seed), sampler), n, cfg.seed)
        out[c] = res
        print(f"    {c:g} | {res['success']:.0%} | {res['avg']:.0%} | " +
              " | ".join(f"{res['stage/' + k]:.0%}" for k in spec["stage_names"]), flush=True)
    return out


# the settings --critic-set may change: the value head's and its updates', and D_on's share
REFIT_FIELDS = CRITIC_FIELDS + ("online_ratio",)


def parse_critic_sets(items):
    """--critic-set FIELD=VALUE ... -> {field: value typed as the run's Config field}."""
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in REFIT_FIELDS:
            raise ValueError(f"--critic-set {item!r}: expected FIELD=VALUE with FIELD one of "
                             f"{', '.join(REFIT_FIELDS)}")
        kind = {f.name: f.type for f in dataclasses.fields(Config)}[name]
        if kind is bool and text.lower() not in ("true", "false"):
            raise ValueError(f"--critic-set {name}: expected true or false, got {text!r}")
        out[name] = text.lower() == "true" if kind is bool else kind(text)
    return out


def refit_head(run, cfg, norm, n_updates, sets, seed=0):
    """(e') critic_refit.refit_critic under the run's config with sets changed, on D_off and, where
    online_ratio > 0, the D_on that the run's online phase kept; the head in eval mode."""
    cfg = SimpleNamespace(**{**vars(cfg), **sets, "device": "cpu"})
    on = load_d_on(run, cfg) if cfg.online_ratio > 0 else None   # online_ratio=0: D_off alone
    if sets:
        print(f"(e') refit with {', '.join(f'{k}={v}' for k, v in sets.items())}", flush=True)
    return refit_critic(cfg, norm, n_updates, on, seed).critic.eval()


def auc(pos, neg):
    """P(pos > neg) + 0.5 P(tie), Mann-Whitney."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    d = pos[:, None] - neg[None, :]
    return float((d > 0).mean() + 0.5 * (d == 0).mean())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run")
    p.add_argument("--phase", default="flowdpg_offline")
    p.add_argument("--held-out", type=int, default=60,
                   help="held-out demonstrations for (a)-(d) (0: D_off's)")
    p.add_argument("--n", type=int, default=2048, help="random chunks for (b)-(d)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rollouts", type=int, default=0,
                   help="(a') also roll out the run's policy this many episodes")
    p.add_argument("--steer", type=float, nargs="+", default=None, metavar="C",
                   help="(e) only: evaluate the deployed policy with its chunks shifted by C along "
                        "grad_a Q (C >= 0)")
    p.add_argument("--steer-episodes", type=int, default=50)
    p.add_argument("--steer-dims", choices=sorted(STEER_DIMS), default="all")
    p.add_argument("--steer-actor", default=None, metavar="PHASE", help="(e) steer this phase's "
                   "deployed actor (e.g. bc_offline) with --phase's critic")
    p.add_argument("--steer-actor-run", default=None, metavar="RUN", help="(e) take "
                   "--steer-actor's policy from this run (the same data and seed) instead")
    p.add_argument("--steer-random", action="store_true",
                   help="(e) shift along random directions (the control)")
    p.add_argument("--refit", type=int, default=0, metavar="N",
                   help="(e') steer with a fresh critic trained N updates on the run's data")
    p.add_argument("--critic-set", action="append", default=[], metavar="FIELD=VALUE",
                   help=f"(e') with --refit: a critic setting ({', '.join(REFIT_FIELDS)})")
    args = p.parse_args(argv)
    if (args.refit or args.critic_set) and (args.steer is None or args.refit < 1):
        raise ValueError("--refit N (N >= 1) and --critic-set go with --steer")
    sets = parse_critic_sets(args.critic_set)
    if args.steer is not None and (args.steer_episodes < 1
                                   or not all(np.isfinite(c) and c >= 0 for c in args.steer)):
        raise ValueError(f"--steer needs finite C >= 0 and --steer-episodes >= 1, got {args.steer} "
                         f"and {args.steer_episodes}")
    torch.manual_seed(args.seed)
    cfg, norm, ema, raw, head = load_run(args.run, args.phase)
    if cfg.method == "bc":
        print("note: a BC run trains no critic; its critics are the initial weights")
    if args.steer is not None:  # (e) alone: it is the slow part (an evaluation per C)
        if args.steer_actor_run and not args.steer_actor:
            raise ValueError("--steer-actor-run needs --steer-actor PHASE")
        src = args.steer_actor_run or args.run
        if args.steer_actor:
            acfg, anorm, actor = load_run(src, args.steer_actor)[:3]
            same = ("env", "task", "obs", "demonstrators", "operator_mix", "n_demos", "seed",
                    "horizon")
            if any(getattr(acfg, k, None) != getattr(cfg, k, None) for k in same) or not all(
                    np.array_equal(getattr(anorm, f), getattr(norm, f))
                    for f in ("obs_mean", "obs_std", "act_low")):
                raise ValueError(f"{src} and {args.run} differ in data, seed or horizon "
                                 f"({', '.join(same)}) or in their normaliser: the critic must see "
                                 f"the actor's inputs")
        else:
            actor = ema
        if args.refit:
            head = refit_head(args.run, cfg, norm, args.refit, sets, args.seed)
        print(f"(e) the {args.steer_actor or args.phase} policy of {src}, steered by the "
              + (f"refit critic ({args.refit} updates)" if args.refit else
                 f"{args.phase} critic of {args.run}"))
        steer_table(cfg, norm, actor, head, args.steer, args.steer_episodes, args.steer_dims,
                    args.steer_random)
        return 0
    if args.held_out:
        seeds = HELD_OUT_SEED0 + np.arange(args.held_out)
        demos, lab, vec = labelled_demos(cfg, seeds)
        where = f"{args.held_out} held-out demonstrations (seeds {seeds[0]}..{seeds[-1]})"
    else:
        own = offline_demos(cfg)
        demos, lab, vec = labelled_demos(cfg, np.arange(len(own)), check=own)
        where = f"the run's own {len(own)} demonstrations (D_off)"
    ch = chunk_episodes(demos, cfg.horizon, False)
    s_all = torch.as_tensor(norm.obs(ch["obs"]), dtype=torch.float32)
    x_all = torch.as_tensor(norm.act(ch["actions"]), dtype=torch.float32)
    q_fn = lambda s, x: head.q_min(s, x)
    with torch.no_grad():
        q_all = torch.cat([q_fn(s_all[i:i + 4096], x_all[i:i + 4096])
                           for i in range(0, len(s_all), 4096)]).numpy()
        adv_all = q_all - torch.cat([head.value(s_all[i:i + 4096])
                                     for i in range(0, len(s_all), 4096)]).numpy()
    ops = np.concatenate([[e["operator"]] * len(e["actions"]) for e in demos])
    counts = {o: sum(e["operator"] == o for e in demos)
              for o in dict.fromkeys(e["operator"] for e in demos)}
    print(f"run {args.run} ({args.phase}) on {where}: {len(s_all)} chunks, operators {counts}, "
          f"demo success {np.mean([e['success'] for e in demos]):.0%}; Q over them mean "
          f"{q_all.mean():.3f}, std {q_all.std():.3f}; alpha {cfg.alpha}, "
          f"lambda_max {cfg.lambda_max}, tau {cfg.tau}")

    # (a) the advantage ranks chunks: better vs worse operator within each stage; succeeded vs
    # retried attempts
    print("(a) within each stage, the better operator's chunks over the worse one's: "
          "stage | n better / worse | AUC by Q - V | AUC by Q")
    for z, name in enumerate(STAGE_NAMES):
        mb, mw = (ch["z"] == z) & (ops == "better"), (ch["z"] == z) & (ops == "worse")
        print(f"    {name:12s} | {mb.sum()} / {mw.sum()} | {auc(adv_all[mb], adv_all[mw]):.3f} | "
              f"{auc(q_all[mb], q_all[mw]):.3f}")
    print("    attempts that succeeded over those retried (chunks starting in the attempt): "
          "kind | n chunks good / retried (attempts) | AUC by Q - V | AUC by Q")
    for j, k in enumerate(KEYS):
        mg, mf = (lab[:, 0] == j) & (lab[:, 1] == 1), (lab[:, 0] == j) & (lab[:, 1] == 0)
        ng_att, nf_att = (len(np.unique(lab[(lab[:, 0] == j) & (lab[:, 1] == gd), 2]))
                          for gd in (1, 0))
        print(f"    {k:12s} | {mg.sum()} / {mf.sum()} ({ng_att} / {nf_att}) | "
              f"{auc(adv_all[mg], adv_all[mf]):.3f} | {auc(q_all[mg], q_all[mf]):.3f}")

    if args.rollouts:
        policy_attempts(cfg, norm, ema, head, args.rollouts, args.seed)

    # (b) Q-discrepancy and the shift's Q gain on a random subset
    idx = torch.randperm(len(s_all))[:args.n]
    s, x1 = s_all[idx], x_all[idx]
    fcfg = flowdpg_cfg(cfg)
    rows = []
    for name, actor in ((("EMA (deployed)", ema),)
                        + ((("raw (trained)", raw),) if raw is not None else ())):
        with torch.no_grad():
            f = flow_terms(actor, s, x1)
            a_hat = project_clean_action(f["x_t"], f["t"], f["v_t"])
            a_ode = sample_actions(actor, s, cfg.ode_steps, x0=torch.zeros_like(x1))
        g = q_gradient(q_fn, s, a_hat)
        delta = adaptive_shift(g, f["u_t"], cfg.alpha, cfg.eps, cfg.adaptive)
        g_ode = q_gradient(q_fn, s, a_ode)
        # ||u|| ~ ||x1 - 0|| at x0 = 0
        d_ode = adaptive_shift(g_ode, a_ode, cfg.alpha, cfg.eps, cfg.adaptive)
        with torch.no_grad():
            q1, qh, qs = q_fn(s, x1), q_fn(s, a_hat), q_fn(s, a_hat + delta)
            qo, qos = q_fn(s, a_ode), q_fn(s, a_ode + d_ode)
        rows.append((name, (qh - q1).abs().mean().item(), (qs - qh).mean().item(),
                     (qs > qh).float().mean().item(), (qo - q1).abs().mean().item(),
                     (qos - qo).mean().item(), (qos > qo).float().mean().item(),
                     (a_hat - x1).flatten(1).norm(dim=1).mean().item(),
                     delta.flatten(1).norm(dim=1).mean().item()))
    print("(b) actor | |Q(a_hat)-Q(x1)| | mean Q(a_hat+D)-Q(a_hat) | share > 0 | "
          "ODE x0=0: |Q(a)-Q(x1)| | Q(a+D)-Q(a) | share > 0 | ||a_hat-x1|| | ||D||")
    for r in rows:
        print(f"    {r[0]:15s} | {r[1]:.4f} | {r[2]:+.5f} | {r[3]:.2f} | {r[4]:.4f} | "
              f"{r[5]:+.5f} | {r[6]:.2f} | {r[7]:.3f} | {r[8]:.3f}")
    with torch.no_grad():                          # does Q depend on the action at a fixed state?
        s8 = s[:256].repeat_interleave(8, 0)
        q8 = q_fn(s8, sample_actions(ema, s8, cfg.ode_steps,
                                     x0=torch.randn(len(s8), *x1.shape[1:]))).view(-1, 8)
        adv = (q_fn(s, x1) - head.value(s)).numpy()
    print(f"    Q's action sensitivity: std of Q over 8 ODE samples (x0 ~ N(0, I)) per state, "
          f"mean over 256 states {q8.std(1).mean().item():.4f}; Q(s, x1) - V(s) mean "
          f"{adv.mean():+.4f}, std {adv.std():.4f}")
    print(f"    (for scale: std of Q over the data {q_all.std():.3f}; std of Q over the data's "
          f"stage-3 chunks {q_all[ch['z'] == 3].std():.3f})")

    # (c) cosine FlowDPG update vs BPTT-DPG gradient under min_i Q_phi_i, 8 batches of 64
    actor = raw if raw is not None else ema
    cos = [update_direction_cosine(actor, q_fn, s[i:i + 64], x1[i:i + 64], cfg.ode_steps, fcfg)
           for i in range(0, min(len(s), 512), 64)]
    print(f"(c) cos(FlowDPG update, BPTT-DPG gradient), {'raw' if raw is not None else 'EMA'} "
          f"actor, {len(cos)} batches of 64: mean {np.mean(cos):+.3f}, std {np.std(cos):.3f}, "
          f"min {np.min(cos):+.3f}, max {np.max(cos):+.3f}")

    # (d) grad_a Q vs the pod-to-pocket direction on held-pod states of the insertion stages
    # (dataset chunks)
    sel = np.flatnonzero(np.isin(ch["z"], (3, 5)) & ~np.isnan(vec[:, 0]))
    sel = sel[torch.randperm(len(sel))[:args.n].numpy()]
    if len(sel):
        g = q_gradient(q_fn, s_all[sel], x_all[sel]).numpy()  # (n, H, A), normalised actions
        rng_ = np.maximum(norm.act_high - norm.act_low, 1e-6)
        g_m = (g * 2 / rng_)[:, :, 5:8].sum(1) / DPOS_SCALE   # dQ / d(commanded metres), right arm
        v = vec[sel]
        cs = lambda u, w: ((u * w).sum(1)
                           / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1) + 1e-12))
        c3, c2 = cs(g_m, v), cs(g_m[:, :2], v[:, :2])
        demo_m = ch["actions"][sel][:, :, 5:8].sum(1)
        c_demo = cs(demo_m[:, :2], v[:, :2])
        print(f"(d) held-pod chunks in insert stages (n {len(sel)}): cos(grad_a Q, pod->pocket) "
              f"xyz mean {c3.mean():+.3f} (share > 0 {np.mean(c3 > 0):.2f}), "
              f"xy mean {c2.mean():+.3f} (share > 0 {np.mean(c2 > 0):.2f}); for reference, "
              f"cos(demo chunk's xy motion, pod->pocket xy) {c_demo.mean():+.3f}")
    hold = np.flatnonzero((ch["z"] >= 1) & (ch["z"] <= 6))
    hold = hold[torch.randperm(len(hold))[:args.n].numpy()]
    if len(hold):
        # (n, H, A), normalised actions
        g2 = q_gradient(q_fn, s_all[hold], x_all[hold]).numpy() ** 2
        share = g2.sum((0, 1)) / g2.sum()
        print(f"    share of ||grad_a Q||^2 on the left arm's yaw, which only holds the case in "
              f"stages 1-6 (n {len(hold)}): {share[3]:.3f} (uniform: {1 / len(share):.3f}); "
              f"per action entry " +
              " ".join(f"{v:.2f}" for v in share))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)

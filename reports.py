"""Reports of a run: the plots (training curves, toy rollouts, stage coverage, values along a
rollout), the tables in the paper's layouts (Table main_airpods per run and over seeds, Table
q2_disturbance) as Markdown/CSV/JSON, and the seed summaries of `evaluate.py summarize`.
"""
import csv
import dataclasses
import json
import os
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

import toy_env
from config import NAMES, Config
from data import ENVS


# ============================================================================ plots
def progress_bar(total, desc, initial=0, unit="step"):
    """A progress bar with an ETA (tqdm) when stdout is a terminal; otherwise a disabled one, whose
    calls do nothing, so that logs and pipes get only the plain lines their callers print."""
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stdout,
                dynamic_ncols=True, disable=not sys.stdout.isatty())


def progress_text(phase, metrics):
    """The logged step's losses in one line: the actor's, lambda, ||a_hat - x1||, the critic's, the
    cosine."""
    cs = f" cos(FlowDPG,BPTT) {np.mean(phase.cos_history[-5:]):+.2f}" if phase.cos_history else ""
    qs = f" q_loss {metrics['critic/q_loss']:.3f}" if "critic/q_loss" in metrics else ""
    acs = (f"actor {metrics['actor/loss']:.3f}" if "actor/loss" in metrics else "critic warm-up") \
        + "".join(f" {n} {metrics[key]:.{p}f}" for n, key, p in (("lam", "actor/lambda", 2),
                                                                  ("proj", "actor/proj_err", 3))
                  if key in metrics)
    return acs + qs + cs + (f" D_on {phase.n_kept} episodes" if phase.online else "")


def report_progress(phase, bar, k, metrics, t0):
    """On a terminal: the bar's step and the losses beside it.  Elsewhere (a log file): one plain
    line about every twentieth of the phase, with the elapsed time and the time left."""
    bar.update(k - bar.n)
    if not bar.disable:
        bar.set_postfix_str(progress_text(phase, metrics), refresh=False)
        return
    every = max(1, phase.n_steps // 20) if phase.n_steps else 500   # a budget: length not known
    if k // every != (k - 1) // every or k == phase.n_steps:
        done, spent = k - phase.k0, time.time() - t0
        left = (f"{spent / max(done, 1) * (phase.n_steps - k):.0f} s left" if phase.n_steps
                else "D_on filling")
        print(f"[{phase.name}] step {k}/{phase.n_steps or '?'}, {spent:.0f} s, {left}: "
              f"{progress_text(phase, metrics)}", flush=True)


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (imported on first use: training needs no
    matplotlib)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curves(metrics_path, out):
    plt = pyplot()
    rows = [json.loads(l) for l in open(metrics_path) if l.strip()]
    keys = ["actor/loss", "actor/bc", "critic/q_loss", "critic/v_loss", "actor/lambda",
            "actor/proj_err", "actor/q_disc", "diag/cos_flowdpg_bptt", "critic/v_mean",
            "critic/q_min_mean"]
    phases = [p for p in dict.fromkeys(r["phase"] for r in rows) if p != "sarm"]
    colors = {p: f"C{i}" for i, p in enumerate(phases)}
    fig, axes = plt.subplots(3, 4, figsize=(18, 9.5))
    plot_learning_curve(axes.flat[-2], learning_curve(rows), colors)
    axes.flat[-1].set_axis_off()
    for ax, key in zip(axes.flat, keys):
        if not any(key in r for r in rows):
            ax.text(0.5, 0.5, f"{key}\nnot logged in this run", ha="center", va="center",
                    fontsize=9)
            ax.set_axis_off()
            continue
        for phase in phases:
            pts = [(r["step"], r[key]) for r in rows if r["phase"] == phase and key in r]
            if phase.endswith("online"):
                offline = phase.replace("online", "offline")
                offline_end = next((r["step"] for r in rows[::-1] if r["phase"] == offline), 0)
                pts = [(s + offline_end, y) for s, y in pts]
            if pts:
                ax.plot(*zip(*pts), label=phase, lw=1, color=colors[phase])
        ax.set_title({"actor/proj_err": "projection error ||a_hat - x1||",
                      "actor/q_disc": "|Q(s,a_hat) - Q(s,x1)|",
                      "diag/cos_flowdpg_bptt": "cos(FlowDPG update, BPTT-DPG grad) (toy only)",
                      "actor/bc": "L_BC (flow matching)", "critic/v_mean": "V_psi(s), batch mean",
                      "critic/q_min_mean": "min_i Q_phi_i(s, a), batch mean"}.get(key, key),
                     fontsize=9)
        ax.set_xlabel("learner step", fontsize=8)
        if key in ("actor/proj_err", "critic/q_loss", "critic/v_loss"):
            ax.set_yscale("log")
    handles = [plt.Line2D([], [], color=colors[p], label=p) for p in phases]
    axes.flat[0].legend(handles=handles, fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def learning_curve(rows):
    """{online phase: [(online episodes, success, Avg), ...]} from metrics.jsonl's rows
    (--eval-every).  Of two points at the same number of episodes (D_on full before the phase's
    last updates) the later one, the phase's last policy, is kept."""
    out = {}
    for r in rows:
        if "curve/success" in r:
            pts = out.setdefault(r["phase"], [])
            if pts and pts[-1][0] == r["curve/episodes"]:
                pts.pop()
            pts.append((r["curve/episodes"], r["curve/success"], r["curve/avg"]))
    return out


def write_learning_curve(run):
    """curve.json in the run folder: {online phase: [[online episodes, success, Avg], ...]}."""
    rows = [json.loads(l) for l in open(os.path.join(run, "metrics.jsonl")) if l.strip()]
    with open(os.path.join(run, "curve.json"), "w") as f:
        json.dump(learning_curve(rows), f, indent=1)


def plot_learning_curve(ax, curve, colors):
    """End-to-end success of the policy against the online episodes collected, one line per online
    phase."""
    if not curve:
        ax.text(0.5, 0.5, "learning curve\nnot measured (--eval-every 0)", ha="center", va="center",
                fontsize=9)
        ax.set_axis_off()
        return
    for phase, pts in curve.items():
        ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "o-", ms=3, lw=1,
                color=colors.get(phase), label=phase)
    ax.set_title("learning curve: success of the deployed policy", fontsize=9)
    ax.set_xlabel("online episodes collected", fontsize=8)
    ax.set_ylabel("Overall, %", fontsize=8)
    ax.set_ylim(-3, 103)
    ax.legend(fontsize=7)


def plot_toy_rollouts(results, policies, critic, norm, out, v_label):
    """Top: rollout paths of each method over the learned value landscape V_psi (key held,
    time 0.3).  Bottom: action samples, 16 chunks drawn by the ODE sampler at each of 6 fixed
    states, as the paths p + STEP * cumsum(a) they would trace in free motion."""
    plt = pyplot()
    xs = np.linspace(-0.97, 0.97, 80)
    X, Y = np.meshgrid(xs, xs)
    obs = (np.stack([X.ravel(), Y.ravel(), X.ravel(), Y.ravel(), np.full(X.size, 0.3)], -1)
           .astype(np.float32))
    with torch.no_grad():
        V = critic.value(torch.as_tensor(norm.obs(obs), dtype=torch.float32,
                                         device=critic.v[0].weight.device))
    V = V.cpu().numpy().reshape(X.shape)
    probe = np.array([[0.0, -0.85, 0.0, -0.5, 0.0], [-0.6, -0.3, -0.6, -0.3, 0.3],
                      [0.6, -0.3, 0.6, -0.3, 0.3], [0.0, -0.3, 0.0, -0.3, 0.3],
                      [-0.6, 0.4, -0.6, 0.4, 0.5], [0.6, 0.4, 0.6, 0.4, 0.5]], np.float32)
    n = len(results)
    fig, axes = plt.subplots(2, n, figsize=(5 * n, 10), squeeze=False)
    bx, by = toy_env.BLOCK_HALF
    for col, (name, episodes) in enumerate(results.items()):
        for row in (0, 1):
            ax = axes[row, col]
            im = ax.contourf(X, Y, V, levels=30, cmap="viridis")
            ax.add_patch(plt.Rectangle((-bx, -by), 2 * bx, 2 * by, color="k"))
            ax.add_patch(plt.Circle(toy_env.GOAL, toy_env.GOAL_RADIUS, fill=False, color="w", lw=2))
            ax.set_xlim(-1, 1)
            ax.set_ylim(-1, 1)
            ax.set_aspect("equal")
        for e in episodes[:30]:
            p = e["obs"][:, :2]
            axes[0, col].plot(p[:, 0], p[:, 1], color="tab:orange" if e["success"] else "tab:red",
                              lw=0.8, alpha=0.8)
            axes[0, col].plot(*e["obs"][0, 2:4], "y*", ms=6)
        axes[0, col].set_title(f"{name}\nrollouts, success "
                               f"{np.mean([e['success'] for e in episodes]):.0%}", fontsize=10)
        chunks = policies[name](np.repeat(probe, 16, axis=0))  # (6 * 16, H, 2) raw actions
        for k, c in enumerate(chunks):
            o = probe[k // 16]
            path = o[:2] + toy_env.STEP * np.cumsum(np.clip(c, -1, 1), axis=0)
            axes[1, col].plot(*np.vstack([o[:2], path]).T, color="w", lw=0.7, alpha=0.7)
        axes[1, col].plot(probe[:, 0], probe[:, 1], "ro", ms=4)
        axes[1, col].set_title(f"{name}\n16 sampled action chunks at 6 states", fontsize=10)
    fig.colorbar(im, ax=axes, shrink=0.6, label=v_label)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def plot_stage_coverage(rollouts, stage_names, out):
    """Cumulative stage coverage (as Fig. q4_stage_coverage): share of evaluation episodes reaching
    each stage."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(1.2 * len(stage_names) + 3, 3.5))
    for name, episodes in rollouts.items():
        cov = 100 * np.array([e["flags"] for e in episodes], float).mean(0)
        ax.plot(range(len(stage_names)), cov, "o-", label=name)
    ax.set_xticks(range(len(stage_names)), [n.replace("_", " ") for n in stage_names], fontsize=8)
    ax.set_ylabel("episodes reaching stage (%)")
    ax.set_ylim(-3, 103)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_rollout_values(ep, sarm, critic, norm, horizon, name, out):
    """Along one evaluation rollout (as App. C, fig:sarm_value): SARM's stage z(o_t) and progress
    phi(o_t), and the learned V_psi(s_t) and min_i Q_phi_i(s_t, a_{t:t+H}) with the chunk the policy
    executed."""
    plt = pyplot()
    obs = torch.as_tensor(ep["obs"][:-1], dtype=torch.float32)
    z, phi = sarm.predict(obs)
    L = len(ep["actions"])
    idx = np.minimum(np.arange(L)[:, None] + np.arange(horizon)[None], L - 1)
    dev = critic.v[0].weight.device
    s = torch.as_tensor(norm.obs(ep["obs"][:-1]), dtype=torch.float32, device=dev)
    a = torch.as_tensor(norm.act(ep["actions"][idx]), dtype=torch.float32, device=dev)
    with torch.no_grad():
        v, q = critic.value(s).cpu().numpy(), critic.q_min(s, a).cpu().numpy()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    a1.plot(phi.numpy(), label="progress phi(o_t)")
    a1b = a1.twinx()
    a1b.step(range(L), z.numpy(), where="post", color="tab:olive", label="stage z(o_t)")
    a1b.plot(range(L + 1), ep["stage"], ":", color="k", lw=0.8, label="true stage")
    a1.set_ylabel("progress")
    a1b.set_ylabel("stage")
    a1.legend(loc="upper left", fontsize=8)
    a1b.legend(loc="lower right", fontsize=8)
    a2.plot(v, label="V_psi(s_t)")
    a2.plot(q, label="min_i Q_phi_i(s_t, a_t)")
    a2.set_xlabel("env step")
    a2.legend(fontsize=8)
    a1.set_title(f"{name}: one evaluation rollout (success {ep['success']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def write_run_plots(run, cfg, spec, rollouts, policies, agents, sarm, norm):
    """The plots of one run (curves.png, stage_coverage.png, rollout_values.png, toy_rollouts.png on
    the toy) and the env's media of the last policy's best evaluation rollout (policy_rollout.gif on
    airpods).  rollouts, policies: {table row: episodes / policy};
    agents: {method name: trained agent}, BC first."""
    plot_curves(os.path.join(run, "metrics.jsonl"), os.path.join(run, "curves.png"))
    plot_stage_coverage(rollouts, spec["stage_names"], os.path.join(run, "stage_coverage.png"))
    last, critic_of = list(rollouts)[-1], next((m for m in agents if m != "BC"), None)
    if critic_of:
        plot_rollout_values(rollouts[last][0], sarm, agents[critic_of].critic, norm, cfg.horizon,
                            last, os.path.join(run, "rollout_values.png"))
    if cfg.env == "toy":                                            # BC trains no critic
        plot_toy_rollouts(rollouts, policies, agents[critic_of or "BC"].critic, norm,
                          os.path.join(run, "toy_rollouts.png"),
                          f"V_psi(s), key held ({critic_of} critic)" if critic_of
                          else "V_psi untrained (BC only)")
    if "media" in spec:  # the last policy's best evaluation rollout, as a GIF
        ep = max(rollouts[last],
                 key=lambda e: (e["success"], int(e["flags"].sum()), -len(e["actions"])))
        t0 = time.time()
        media = spec["media"](ep, os.path.join(run, "policy_rollout.gif"), last)
        print(f"[media] {media['gif']} ({media['frames']} frames, seed {ep['seed']}, "
              f"{int(ep['flags'].sum())} stages reached) and {media['sheet']}, "
              f"{time.time() - t0:.0f} s")


# ============================================================================ tables
def table_columns(spec):
    """Table main_airpods' layout: one column per stage, then Overall (end-to-end success)
    and Avg; + return."""
    cols = [f"stage/{n}" for n in spec["stage_names"]] + ["success", "avg", "return"]
    names = {"success": "Overall", "avg": "Avg"}
    return cols, ["method"] + [names.get(c, c.replace("stage/", "").replace("_", " "))
                               for c in cols]


def markdown_table(header, rows):
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] +
                     ["| " + " | ".join(r) + " |" for r in rows])


def write_table(results, spec, run, caption, stem="results"):
    cols, header = table_columns(spec)
    fmt = lambda c, v: f"{v:.2f}" if c == "return" else f"{100 * v:.0f}%"
    text = markdown_table(header, [[name] + [fmt(c, r[c]) for c in cols]
                                 for name, r in results.items()])
    print(f"\n{caption}\n{text}\n")
    if run:
        open(os.path.join(run, f"{stem}.md"), "w").write(f"{caption}\n\n{text}\n")
        with open(os.path.join(run, f"{stem}.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows([[name] + [r[c] for c in cols] for name, r in results.items()])
        json.dump(results, open(os.path.join(run, f"{stem}.json"), "w"), indent=2)


def paired_table(all_results, seeds):
    """Overall per seed, and each method's difference from the first row (BC; a table's full method)
    seed by seed. Every method of a seed draws the same mini-batch stream (train.train_phase) and is
    evaluated on the same episodes (rollouts.evaluate), so the difference is paired: its spread is
    what a claim "above the first row" must beat.  Needs two or more seeds."""
    names = list(all_results[0])
    pct = {n: np.array([r[n]["success"] for r in all_results]) * 100 for n in names}
    ms = lambda x, sign="": f"{x.mean():{sign}.1f} ± {x.std(ddof=1):.1f}"
    rows = []
    for i, n in enumerate(names):
        d = pct[n] - pct[names[0]]
        rows.append([n, " / ".join(f"{v:.0f}" for v in pct[n]), ms(pct[n]),
                     "" if i == 0 else " / ".join(f"{x:+.0f}" for x in d),
                     "" if i == 0 else ms(d, "+")])
    return (f"Overall per seed {seeds} (%), and the paired difference from {names[0]}, "
            f"seed by seed\n\n" + markdown_table(["method", "Overall per seed", "mean ± std",
                                                  f"− {names[0]} per seed", "mean ± std"], rows))


def paired_interval(d, level=0.95, resamples=10_000):
    """The 95 % bootstrap interval over seeds of the mean paired difference d (one value per seed),
    by scipy.stats.bootstrap's percentile method with a fixed seed; (nan, nan) under two seeds or no
    spread."""
    from scipy.stats import bootstrap
    d = np.asarray(d, float)
    if len(d) < 2 or np.all(d == d[0]):
        return (float(d[0]), float(d[0])) if len(d) >= 2 else (float("nan"), float("nan"))
    ci = bootstrap((d,), np.mean, confidence_level=level, n_resamples=resamples,
                   method="percentile", random_state=np.random.default_rng(0)).confidence_interval
    return float(ci.low), float(ci.high)


def paired_interval_table(all_results, seeds, base=None):
    """Each other method's mean paired difference in Overall from the row base (default: the
    first), with its 95 % bootstrap interval over the seeds (paired_interval): a claim "above base"
    needs the interval above 0."""
    names = list(all_results[0])
    base = names[0] if base is None else base
    pct = {n: np.array([r[n]["success"] for r in all_results]) * 100 for n in names}
    rows = []
    for n in names:
        if n == base:
            continue
        d = pct[n] - pct[base]
        lo, hi = paired_interval(d)
        rows.append([n, f"{d.mean():+.1f}", f"[{lo:+.1f}, {hi:+.1f}]"])
    return (f"Paired difference in Overall from {base} over seeds {seeds}, with its 95 % "
            f"bootstrap interval (scipy.stats.bootstrap, percentile, 10,000 resamples)\n\n"
            + markdown_table(["method", f"− {base}, points", "95 % interval"], rows))


def summarize_seeds(all_results, spec, out_dir, seeds, n_eval, stem="summary", groups=None,
                    title="", curves=None, paired_from=()):
    """Mean +- sample std over seeds, one row per method (the README table); with each seed's
    <out_dir>/s<seed>/disturbance.json present, also Table q2_disturbance pooled over the seeds.
    Writes <stem>.md, <stem>.csv (the per-seed values) and <stem>.json in out_dir.  groups
    {row: family}: a family's heading row goes before its first row (Table main_airpods' layout).
    curves {seed: {row: [[online episodes, success, Avg], ...]}} (the runs' --eval-every): kept in
    <stem>.json under "curve" and drawn in <stem>_curves.png.  paired_from: rows from which a
    paired-interval table is also given (the first row's always is, once)."""
    cols, header = table_columns(spec)
    rows, seen = [], set()
    for name in all_results[0]:
        fam = (groups or {}).get(name)
        if fam and fam not in seen:
            seen.add(fam)
            rows.append([f"*{fam}*"] + [""] * len(cols))
        cells = [name]
        for c in cols:
            x = np.array([r[name][c] for r in all_results]) * (1 if c == "return" else 100)
            sd = x.std(ddof=1) if len(x) > 1 else 0.0
            cells.append(f"{x.mean():.2f} ± {sd:.2f}" if c == "return"
                         else f"{x.mean():.0f} ± {sd:.0f}%")
        rows.append(cells)
    text = (f"{title}{': ' if title else ''}mean ± sample std over seeds {seeds}, {n_eval} "
            f"evaluation episodes each\n\n{markdown_table(header, rows)}")
    if len(all_results) > 1:
        text += "\n\n" + paired_table(all_results, seeds) + "".join(
            "\n\n" + paired_interval_table(all_results, seeds, base)
            for base in dict.fromkeys([next(iter(all_results[0])), *paired_from]))
    dist_paths = [os.path.join(out_dir, f"s{sd}", "disturbance.json") for sd in seeds]
    if all(os.path.exists(p) for p in dist_paths):
        dist = [json.load(open(p)) for p in dist_paths]
        names = list(next(iter(dist[0].values())))
        from airpods_env import DISTURBANCE_LABELS  # only AirPods runs have disturbance tables
        drows = [q2_row(DISTURBANCE_LABELS[fam],
                        {k: tuple(sum(d[fam][k][c] for d in dist)
                                  for c in ("n_recovered", "n_fired")) for k in names})
                 for fam in dist[0]]
        text += (f"\n\nRecovery under disturbance (Table q2_disturbance layout), "
                 f"recovered/fired pooled over seeds {seeds}\n\n"
                 f"{markdown_table(['Disturbance', *names, 'Δ'], drows)}")
    print(f"\n{text}")
    os.makedirs(out_dir, exist_ok=True)
    open(os.path.join(out_dir, f"{stem}.md"), "w").write(text + "\n")
    with open(os.path.join(out_dir, f"{stem}.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed"] + header)
        w.writerows([[sd, name] + [r[name][c] for c in cols]
                     for sd, r in zip(seeds, all_results) for name in r])
    out = {"seeds": list(seeds), "results": all_results, **({"curve": curves} if curves else {})}
    json.dump(out, open(os.path.join(out_dir, f"{stem}.json"), "w"), indent=2)
    if curves:
        plot_seed_curves(curves, os.path.join(out_dir, f"{stem}_curves.png"))
    return text


def plot_seed_curves(curves, out):
    """Learning curves over seeds: success against online episodes, one colour per row, a thin line
    per seed and the mean over the seeds where they share their points."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    seeds = lambda n: f"{n} seed{'s' * (n > 1)}"
    rows = list(dict.fromkeys(r for per_row in curves.values() for r in per_row))
    for i, row in enumerate(rows):
        color = f"C{i}"
        runs = [per_row[row] for per_row in curves.values() if row in per_row]
        xs = [p[0] for p in runs[0]]
        shared = all([p[0] for p in pts] == xs for pts in runs)
        for j, pts in enumerate(runs):
            ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "-", lw=0.6, alpha=0.4,
                    color=color, label=None if shared or j else f"{row}, {seeds(len(runs))}")
        if shared:
            mean = np.mean([[100 * p[1] for p in pts] for pts in runs], axis=0)
            ax.plot(xs, mean, "o-", ms=3, lw=1.5, color=color,
                    label=f"{row}, mean of {seeds(len(runs))}")
    ax.set_xlabel("online episodes collected", fontsize=8)
    ax.set_ylabel("Overall, %", fontsize=8)
    ax.set_ylim(-3, 103)
    ax.set_title("learning curves: success of the deployed policy (thin: one seed)", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    fig.tight_layout()
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)


def summarize_dir(base, paired_from=(), rename=()):
    """`evaluate.py summarize DIR`: the seeds table of finished runs DIR/s<seed>/ (run separately,
    e.g. in parallel)."""
    runs = (sorted(d for d in os.listdir(base) if d.startswith("s") and d[1:].isdigit()
                   and os.path.exists(os.path.join(base, d, "results.json")))
            if os.path.isdir(base) else [])
    if not runs:
        raise FileNotFoundError(f"{base} has no finished runs s<seed>/results.json")
    return summarize_runs([os.path.join(base, d) for d in runs], base, paired_from, rename)


# a field an older run's config lacks has its default
CONFIG_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Config)}
# fields that do not name a variant: where and how a run ran, and the Table q2 trials,
# which train nothing
SAME_RUN_KEYS = ("run_dir", "resume", "data_dir", "device", "plots", "seed", "disturbance_trials")


def summarize_runs(seed_groups, out_dir, paired_from=(), rename=()):
    """`evaluate.py summarize RUN[,RUN ...]` per seed: the seeds table of runs made one method per
    folder.  Each argument is one seed: its folders' results.json rows are merged, in the order
    given.  A row name met again keeps both: identical results (an offline phase re-evaluated in a
    resumed copy) are kept once; otherwise the later one is named by the config fields in which its
    run differs from the earlier one's (e.g. "FlowDPG (offline) [alpha=0.0]").  Every seed must give
    the same rows, and its folders the same seed, env, task and episodes.  rename: (row, name)
    pairs, each row shown under the new name (curves and paired tables alike)."""
    per_seed, seeds, env_of, curves = [], [], None, {}
    for group in seed_groups:
        merged, origin, seed = {}, {}, None
        for d in group.split(","):
            paths = [os.path.join(d, f) for f in ("config.json", "results.json")]
            if not all(os.path.exists(q) for q in paths):
                raise FileNotFoundError(f"{d} holds no finished run (config.json and results.json)")
            try:
                cfg, res = (json.load(open(q)) for q in paths)
            except json.JSONDecodeError as e:
                raise ValueError(f"{d}: config.json or results.json "
                                 f"is not valid JSON ({e})") from None
            key = (cfg["env"], cfg.get("task", "standard"), cfg.get("obs", "state"),
                   cfg["eval_episodes"])
            if seed is not None and cfg["seed"] != seed:
                raise ValueError(f"{group}: one argument is one seed, but {d} has seed "
                                 f"{cfg['seed']}, not {seed}")
            if env_of is not None and key != env_of[0]:
                raise ValueError(f"{d} is {key} (env, task, obs, evaluation episodes), "
                                 f"{env_of[1]} is {env_of[0]}")
            seed, env_of = cfg["seed"], env_of or (key, d)
            path = os.path.join(d, "curve.json")
            phases = json.load(open(path)) if os.path.exists(path) else {}
            for name, r in res.items():
                row = name
                if name in merged and merged[name] == r:
                    continue
                if name in merged:
                    base = origin[name]
                    value = lambda c, k: c.get(k, CONFIG_DEFAULTS.get(k))
                    diff = [f"{k}={value(cfg, k)}" for k in sorted(set(cfg) | set(base))
                            if k not in SAME_RUN_KEYS and value(cfg, k) != value(base, k)]
                    name = f"{name} [{', '.join(diff) or os.path.basename(os.path.normpath(d))}]"
                merged[name], origin[name] = r, cfg
                for phase, pts in phases.items():   # the online phase's curve, under its row
                    if row == f"{NAMES[phase.rsplit('_', 1)[0]]} (+online)":
                        curves.setdefault(str(cfg["seed"]), {})[name] = pts
        if per_seed and list(merged) != list(per_seed[0]):
            raise ValueError(f"seed {seed} has the rows {list(merged)}, "
                             f"seed {seeds[0]} has {list(per_seed[0])}")
        per_seed.append(merged)
        seeds.append(seed)
    (env, task, obs, n_eval), _ = env_of
    rows = list(per_seed[0])
    new = dict(rename)
    for old, name in new.items():
        if old not in rows:
            raise ValueError(f"--rename {old!r}: no such row; the rows are {rows}")
        if (name in rows and name not in new) or list(new.values()).count(name) > 1:
            raise ValueError(f"--rename {old!r} {name!r}: a row is already named {name!r}")
    per_seed = [{new.get(k, k): r for k, r in merged.items()} for merged in per_seed]
    curves = {sd: {new.get(k, k): pts for k, pts in rows.items()} for sd, rows in curves.items()}
    os.makedirs(out_dir, exist_ok=True)
    names = list(per_seed[0])
    missing = [b for b in paired_from if b not in names]
    if missing:
        raise ValueError(f"--paired-from {missing[0]!r}: no such row; the rows are {names}")
    summarize_seeds(per_seed, ENVS[env](task, obs), out_dir, seeds, n_eval, curves=curves,
                    paired_from=paired_from)
    return per_seed


def q2_row(label, cells):
    """One row of Table q2_disturbance: cells = {policy: (recovered, fired)}, then
    Δ = +Online − Offline ("-" where either is missing or never fired)."""
    pct = lambda rec, fired: f"{100 * rec / fired:.0f}% ({rec}/{fired})" if fired else "-"
    (ra, fa), (rb, fb) = cells.get("Offline", (0, 0)), cells.get("+Online", (0, 0))
    delta = f"{100 * (rb / fb - ra / fa):+.0f}%" if fa and fb else "-"
    return [label, *(pct(*c) for c in cells.values()), delta]


def write_disturbance_table(out, seed, n, run):
    """Table q2_disturbance from out = {family: {policy: eval results}}
    (rollouts.disturbance_table): printed, and saved as disturbance.{md,csv,json} in run."""
    names = list(next(iter(out.values())))
    from airpods_env import DISTURBANCE_LABELS  # only AirPods runs have disturbance tables
    rows = [q2_row(DISTURBANCE_LABELS[fam],
                   {k: (res[k]["n_recovered"], res[k]["n_fired"]) for k in names})
            + [" / ".join(f"{res[k].get('n_stage_recovered', '-')}/{res[k]['n_fired']}"
                          for k in names)]
            + [" / ".join(f"{100 * res[k]['success']:.0f}%" for k in names)]
            for fam, res in out.items()]
    header = ["Disturbance", *names, "Δ", f"stage re-reached ({' / '.join(names)})",
              f"success over all {n} trials ({' / '.join(names)})"]
    text = (f"Recovery rates (Table q2_disturbance layout): success among the trials in which the "
            f"disturbance fired (recovered/fired), {n} trials per family, seed {seed}; "
            f"'stage re-reached': the undone stage (adapt_grasp: the next one) was reached again "
            f"after the disturbance\n\n{markdown_table(header, rows)}")
    print(f"\n{text}\n")
    open(os.path.join(run, "disturbance.md"), "w").write(text + "\n")
    cols = ("recovery", "n_recovered", "n_stage_recovered", "n_fired", "success")
    with open(os.path.join(run, "disturbance.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["disturbance"] + [f"{k} {c}" for k in names for c in cols])
        w.writerows([[fam] + [res[k].get(c, "") for k in names for c in cols]
                     for fam, res in out.items()])
    json.dump(out, open(os.path.join(run, "disturbance.json"), "w"), indent=2)
    return out

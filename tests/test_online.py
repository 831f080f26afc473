"""The online phase of train.py, each guarantee checked on its own (not against a reference run,
which would share a bug): the N_sync sync of the deployed policy, lambda carrying on at N_off + k,
the online critic warm-up, a NaN loss, Ctrl-C with the rollout worker, and a rollout worker that
keeps dying."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from test_train import ROOT, TINY, children_of, read_metrics, wait_gone

import config
import data
import methods
import online
import rollouts
import train
from dit import euler_integrate
from flowdpg import flowdpg_loss


def clone(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture
def online_steps(monkeypatch):
    """Spy on train.update: {online step k: (agent.policy before, agent.policy after, critics
    before, critics after)}; update's step is N_off + k online (lambda's step), 1..N_off offline
    (--method flowdpg)."""
    seen, real = {}, train.update

    def spy(agent, batch, cfg, k, *a, **kw):
        before = (clone(agent.policy), clone(agent.critic))
        metrics = real(agent, batch, cfg, k, *a, **kw)
        if k > cfg.n_off:
            seen[k - cfg.n_off] = (*before, clone(agent.policy), clone(agent.critic))
        return metrics
    monkeypatch.setattr(train, "update", spy)
    return seen


@pytest.mark.slow
def test_the_deployed_policy_is_synced_every_n_sync_steps(tmp_path, monkeypatch, online_steps):
    """In-process rollouts every 5 steps (steps 1, 6, 11), N_sync 5, 12 online steps, an EMA of the
    weights (the deployed policy is the EMA copy, not the raw actor): the rollouts of step 1 run the
    offline policy, those of step 6 the policy as of step 5, those of step 11 the policy as of
    step 10, and the checkpoint's deployed policy is the policy of step 10, not that of step 12."""
    rolled = []  # the weights each rollout batch ran
    real = online.make_policy

    def spy(actor, norm, cfg, gen, sampler=None, explore=False):
        if explore:
            rolled.append(clone(actor))
        return real(actor, norm, cfg, gen, sampler, explore)
    monkeypatch.setattr(online, "make_policy", spy)
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "flowdpg", "--n-on", "12", "--ema-decay", "0.5",
                       "--run-dir", run])
    assert sorted(online_steps) == list(range(1, 13))
    policy_after = {k: v[2] for k, v in online_steps.items()}
    offline = torch.load(os.path.join(run, "ckpt_flowdpg_offline.pt"), weights_only=True)
    assert same(online_steps[1][0], offline["ema"]) and not same(offline["ema"], offline["actor"])
    assert len(rolled) == 3
    assert same(rolled[0], offline["ema"])
    assert same(rolled[1], policy_after[5]) and same(rolled[2], policy_after[10])
    assert not same(rolled[1], rolled[0]) and not same(rolled[2], rolled[1])
    ck = torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"), weights_only=True)
    assert ck["step"] == 12 and same(ck["ema"], policy_after[12])
    assert same(ck["deployed"], policy_after[10]) and not same(ck["deployed"], policy_after[12])


@pytest.mark.slow
def test_lambda_carries_on_from_n_off_in_the_online_phase(tmp_path):
    """N_warmup 40 > N_off 20: offline lambda_k = 0.5 k / 40 (k = 1..20, up to 0.25), online it goes
    on at N_off + k (0.2625 .. 0.375), and does not start again from 0."""
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "flowdpg", "--n-warmup", "40", "--log-every", "1",
                       "--run-dir", run])
    rows = read_metrics(run)
    for phase, ks in (("flowdpg_offline", range(1, 21)), ("flowdpg_online", range(21, 31))):
        got = [(r["step"], r["actor/lambda"]) for r in rows if r["phase"] == phase]
        assert got == [(k - ks[0] + 1, pytest.approx(0.5 * k / 40)) for k in ks], phase


@pytest.mark.slow
def test_critic_warmup_on_updates_the_critics_alone_first(tmp_path, online_steps):
    """--critic-warmup-on 4: online steps 1-4 change the critics and leave the actor as it was
    (nothing logged for it); steps 5-10 change both."""
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "flowdpg", "--critic-warmup-on", "4", "--log-every", "1",
                       "--run-dir", run])
    assert sorted(online_steps) == list(range(1, 11))
    for k, (pol0, head0, pol1, head1) in online_steps.items():
        assert not same(head0, head1), k                          # the critics train at every step
        assert same(pol0, pol1) == (k <= 4), k                    # the actor from step 5 on
    rows = [r for r in read_metrics(run) if r["phase"] == "flowdpg_online"]
    assert [r["step"] for r in rows] == list(range(1, 11))
    assert ([("actor/loss" in r, "critic/q_loss" in r) for r in rows]
            == [(False, True)] * 4 + [(True, True)] * 6)


def test_online_alpha_scale_scales_the_shift_online_only(tmp_path, monkeypatch):
    """--online-alpha-scale 0.5 with --alpha 0.3: every offline learner update sees alpha 0.3 and
    every online one 0.15 (Eq. (adaptive)'s shift, online only); the run's config keeps 0.3."""
    real, alphas = train.update, []

    def recorded(agent, batch, cfg, k, diagnostics=True, actor=True):
        alphas.append(cfg.alpha)
        return real(agent, batch, cfg, k, diagnostics, actor)
    monkeypatch.setattr(train, "update", recorded)
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "flowdpg", "--alpha", "0.3", "--online-alpha-scale", "0.5",
                       "--run-dir", run])
    assert alphas == [0.3] * 20 + [pytest.approx(0.15)] * 10
    saved = json.load(open(os.path.join(run, "config.json")))
    assert (saved["alpha"], saved["online_alpha_scale"]) == (0.3, 0.5)


@pytest.mark.slow
def test_critic_steps_on_adds_critic_updates_online_only(tmp_path, monkeypatch):
    """--critic-steps-on 3: each online step k runs the learner update once with the actor, then
    twice for the critics alone, on fresh batches; the offline phase is unchanged (one update per
    step, with the actor)."""
    real, calls = train.update, []

    def counted(agent, batch, cfg, k, diagnostics=True, actor=True):
        calls.append((k, actor))
        return real(agent, batch, cfg, k, diagnostics, actor)
    monkeypatch.setattr(train, "update", counted)
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "flowdpg", "--critic-steps-on", "3", "--run-dir", run])
    offline, online = calls[:20], calls[20:]
    assert offline == [(k, True) for k in range(1, 21)]
    assert online == [(20 + k, a) for k in range(1, 11) for a in (True, False, False)]
    ck = torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"), weights_only=True)
    assert ck["step"] == 10 and ck["done"]


@pytest.mark.slow
def test_a_nan_loss_stops_the_run_with_phase_step_and_metric(tmp_path, monkeypatch, capsys):
    """A NaN reward in the mini-batch of online step 7 (checkpoints every 5 steps): the command line
    stops with one line naming the phase, its step and the metric; the phase's checkpoint still
    holds step 5, finite, and --resume continues from there to the end."""
    run = str(tmp_path / "run")
    argv = TINY + ["--method", "flowdpg", "--ckpt-every", "5", "--run-dir", run]
    real, calls = train.mixed_batch, []

    def poisoned(off_buf, on_buf, n, ratio, gen, bc_rows="all"):
        b = real(off_buf, on_buf, n, ratio, gen, bc_rows)
        if on_buf is not None:                                            # online
            calls.append(1)
            if len(calls) == 7:
                b = dict(b, r=torch.full_like(b["r"], float("nan")))
        return b
    monkeypatch.setattr(train, "mixed_batch", poisoned)
    with pytest.raises(SystemExit) as e:
        train.run_cli(lambda: train.main(argv))
    assert e.value.code == ("error: critic/q_loss became nan at flowdpg_online step 7/10; stopping "
                            "(last checkpoint kept)")
    ck = torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"), weights_only=True)
    assert ck["step"] == 5 and not ck["done"]
    for part in ("actor", "head", "deployed"):
        assert all(torch.isfinite(v).all() for v in ck[part].values()), part
    monkeypatch.setattr(train, "mixed_batch", real)
    capsys.readouterr()
    res = train.main(argv + ["--resume"])
    assert "[flowdpg_online] resumed at step 5/10" in capsys.readouterr().out
    assert "FlowDPG (+online)" in res
    assert torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"), weights_only=True)["done"]
    assert [r["step"] for r in read_metrics(run) if r["phase"] == "flowdpg_online"] == [5, 10]


@pytest.mark.slow
def test_ctrl_c_in_the_online_phase_stops_the_worker_and_keeps_the_checkpoint(tmp_path, capsys):
    """Ctrl-C (SIGINT to the foreground process group, as a terminal sends it) during the online
    phase with --async-rollouts: the learner exits with its one-line message, the rollout worker is
    gone, and the online checkpoint is intact: --resume continues from it."""
    run = str(tmp_path / "run")
    n_on = 400  # long enough that the signal lands mid-phase on a fast, idle machine too
    args = [sys.executable, "train.py", *TINY, "--method", "flowdpg", "--n-on", str(n_on),
            "--ckpt-every", "5", "--diag-every", "1000", "--async-rollouts", "--run-dir", run]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    ck = os.path.join(run, "ckpt_flowdpg_online.pt")
    with open(tmp_path / "out.txt", "w+") as log:
        # its own group, as a terminal's foreground job; SIGINT at its default even where this test
        # runs with it ignored (a background job of a non-interactive shell inherits SIG_IGN, and
        # Python then keeps it)
        proc = subprocess.Popen(args, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, text=True,
                                env=env, start_new_session=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline, step = time.time() + 300, None
        try:
            while time.time() < deadline and proc.poll() is None and step is None:
                try:
                    st = torch.load(ck, weights_only=True)["step"] if os.path.exists(ck) else 0
                except Exception:                                     # being replaced right now
                    st = 0
                step = st if 0 < st <= n_on // 4 else None
                time.sleep(0.02)
            assert step is not None, f"no online checkpoint mid-phase; exit code {proc.poll()}"
            children = children_of(proc.pid)
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        log.seek(0)
        text = log.read()
    worker = int(text.split("[online] rollout worker started (pid ")[1].split(";")[0])
    assert worker in children
    assert proc.returncode == 1, text[-2000:]
    assert text.rstrip().endswith("interrupted: the last checkpoint is kept; "
                                  "rerun with --resume to continue")
    assert "Traceback" not in text, text[-3000:]
    assert wait_gone(children, timeout=15) == []  # the worker (and any helper) ended too
    kept = torch.load(ck, weights_only=True)  # intact: loadable, mid-phase
    assert kept["phase"] == "flowdpg_online" and step <= kept["step"] < n_on and not kept["done"]
    assert kept["n_eps"] > 0 and len(kept["on_buf"]["s"]) > 0
    capsys.readouterr()
    # in process: no second python start
    assert "FlowDPG (+online)" in train.main(args[2:] + ["--resume"])
    assert f"[flowdpg_online] resumed at step {kept['step']}/{n_on}" in capsys.readouterr().out
    final = torch.load(ck, weights_only=True)
    assert final["done"] and final["step"] == n_on and final["n_eps"] >= kept["n_eps"]


@pytest.mark.slow
def test_a_rollout_worker_that_keeps_dying_is_a_clear_error_not_a_hang(capsys):
    """A worker that dies at every start (here: an env it cannot build) is restarted max_restarts
    times, then poll raises an error that says so, long before its own timeout; stop() then returns
    at once."""
    cfg, _ = train.parse_args(["--env", "toy", "--rollout-episodes", "1"])
    norm = data.Normalizer.fit(data.ENVS["toy"]("standard")["demos"](2, 0, "data"))
    actor = train.make_agent(cfg, 5, 2, "flowdpg").actor
    w = rollouts.RolloutWorker(dataclasses.replace(cfg, env="no-such-env"), norm, actor, seed0=0,
                               max_restarts=1)
    t0 = time.time()
    try:
        with pytest.raises(RuntimeError,
                           match=r"^rollout worker died 2 times \(exit code 1\); stopping$"):
            w.poll(block=True, timeout=60)
        assert time.time() - t0 < 50 and w.restarts == 1 and not w.proc.is_alive()
        assert capsys.readouterr().out.count("rollout worker died (exit code 1); restart 1/1") == 1
    finally:
        w.stop()
    assert not w.proc.is_alive()


def test_online_bc_rows_mask_the_demonstrations_and_the_successful_episodes():
    """--online-bc-rows: the batch's first int(n (1 - ratio)) rows are D_off's; "d_off" masks them,
    and "d_off+success" adds D_on's rows of successful episodes.  "all" adds no mask
    (Algorithm 1)."""
    def buf(n, success):
        return {"s": torch.zeros(n, 3), "a": torch.zeros(n, 2, 1), "r": torch.zeros(n),
                "ep_success": torch.tensor([float(success)] * n)}
    off = buf(50, False)
    on = {k: torch.cat([a, b]) for (k, a), b in zip(buf(50, True).items(), buf(50, False).values())}
    g = torch.Generator().manual_seed(0)
    assert "bc_mask" not in train.mixed_batch(off, on, 16, 0.5, g)
    b = train.mixed_batch(off, on, 16, 0.5, g, "d_off")
    assert b["bc_mask"].tolist() == [True] * 8 + [False] * 8
    b = train.mixed_batch(off, on, 16, 0.5, g, "d_off+success")
    assert b["bc_mask"].tolist() == [True] * 8 + (b["ep_success"][8:] > 0.5).tolist()
    assert 0 < int(b["ep_success"][8:].sum()) < 8  # both kinds of D_on row were drawn


def test_explore_sigma_scales_the_online_collection_s_noise_only():
    cfg = train.Config(env="toy", horizon=3, device="cpu", x0_zero=True, explore_sigma=0.3)
    norm = data.Normalizer(torch.zeros(2).numpy(), torch.ones(2).numpy(), -torch.ones(1).numpy(),
                           torch.ones(1).numpy())
    actor = type("A", (), {"cfg": type("C", (), {"action_dim": 1})})()
    x0_of = lambda explore, sigma: rollouts.make_policy(
        actor, norm, dataclasses.replace(cfg, explore_sigma=sigma),
        torch.Generator().manual_seed(1), sampler=lambda s, x0: x0,
        explore=explore)(torch.zeros(4, 2).numpy())
    drawn, scaled = x0_of(True, 1.0), x0_of(True, 0.3)
    assert abs(drawn).max() > 0.1 and (abs(scaled - 0.3 * drawn) < 1e-6).all()
    assert (x0_of(False, 0.3) == 0).all() and (x0_of(True, 0.0) == 0).all()   # deployment: x0 = 0


def test_online_x1_policy_puts_the_policy_s_own_chunk_on_d_on_rows_outside_l_bc():
    """--online-x1 policy: on the batch's D_on rows outside bc_mask, L_distill's x1 is the policy's
    own chunk (its deployed weights, x0 = 0, T Euler steps); the masked rows keep the data's.  With
    data (the default) the stored chunks stay, so far-off D_on actions raise L_distill."""
    cfg = train.Config(env="toy", horizon=4, dit_dim=16, dit_depth=1, dit_heads=2, ode_steps=3,
                       critic_hidden=16, device="cpu", x0_zero=True, ema_decay=0.9,
                       online_bc_rows="d_off", online_x1="policy")
    torch.manual_seed(0)
    agent = train.make_agent(cfg, 5, 2, "flowdpg")
    with torch.no_grad():                                   # the EMA (deployed) apart from theta
        for p in agent.actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    s, a = torch.randn(8, 5), torch.randn(8, 4, 2)
    a[4:] = 50.0                                            # D_on rows far from any policy chunk
    batch = {"s": s, "a": a, "bc_mask": torch.arange(8) < 4}
    own = euler_integrate(agent.policy, s[4:], torch.zeros(4, 4, 2), 3)
    expect = {}
    for name, x1 in (("policy", torch.cat([a[:4], own])), ("data", a)):
        torch.manual_seed(1)
        _, expect[name] = flowdpg_loss(agent.actor, agent.critic.q_min, s, x1, 0.2,
                                       config.flowdpg_cfg(cfg), diagnostics=False,
                                       bc_mask=batch["bc_mask"])
    torch.manual_seed(1)
    got = methods.flow_actor(agent, agent.actor, batch, cfg, 1, 0.2, False)
    assert got["actor/distill"] == pytest.approx(expect["policy"]["actor/distill"], rel=1e-6)
    assert got["actor/bc"] == pytest.approx(expect["policy"]["actor/bc"], rel=1e-6)
    assert expect["data"]["actor/distill"] > 10 * expect["policy"]["actor/distill"]
    with pytest.raises(ValueError, match="--online-x1 policy needs --online-bc-rows"):
        dataclasses.replace(cfg, online_bc_rows="all").validate()


@pytest.mark.slow
def test_oracle_reward_on_relabels_d_on_alone(tmp_path, monkeypatch):
    """--oracle-reward-on: D_on's rewards are the privileged labels of the rollouts the phase
    collected (not SARM's), and D_off's are SARM's as before: the offline phase is the run's
    without the option, weight for weight."""
    collected = []
    real = online.rollout

    def spy(*args, **kwargs):
        eps = real(*args, **kwargs)
        collected.extend(eps)
        return eps
    monkeypatch.setattr(online, "rollout", spy)
    plain, relabelled = str(tmp_path / "plain"), str(tmp_path / "relabelled")
    train.main(TINY + ["--method", "flowdpg", "--run-dir", plain, "--n-on", "0"])
    cfg, _ = train.parse_args(TINY + ["--method", "flowdpg", "--oracle-reward-on"])
    train.main(TINY + ["--method", "flowdpg", "--run-dir", relabelled, "--oracle-reward-on"])
    a, b = (torch.load(os.path.join(r, "policy_flowdpg_offline.pt"), weights_only=True)["actor"]
            for r in (plain, relabelled))
    assert same(a, b)
    ck = torch.load(os.path.join(relabelled, "ckpt_flowdpg_online.pt"), weights_only=True)
    chunks = data.chunk_episodes([e for e in collected if not e["unstable"]], cfg.horizon)
    oracle = data.label_rewards(chunks, None, train.sarm_rcfg(cfg), oracle=True)["r"]
    assert ck["on_buf"]["r"].shape == (len(oracle),)
    assert torch.allclose(ck["on_buf"]["r"], torch.as_tensor(oracle, dtype=torch.float32))


def test_online_stop_z_ends_an_episode_failed_at_the_first_far_out_observation():
    """rollouts.operator_stop (--online-stop-z C): the episode ends at the first observation after
    a step with a z-score beyond C, not a success, marked stopped; its last chunks are terminal and
    failed (data.chunk_episodes), and no stored state after the reset lies beyond C.  Without the
    stop the same episodes run on past such observations."""
    spec = data.ENVS["toy"]("standard")
    demos = spec["demos"](6, 0, "data")
    norm = data.Normalizer.fit(demos)
    H, c = 4, 2.5
    A = demos[0]["actions"].shape[1]
    drift = lambda obs: np.ones((len(obs), H, A), np.float32)      # one corner: walks away
    cfg = train.Config(env="toy", online_stop_z=c)
    assert rollouts.operator_stop(train.Config(env="toy"), norm) is None
    free = rollouts.rollout(spec, drift, [5, 6])
    stopped = rollouts.rollout(spec, drift, [5, 6], stop=rollouts.operator_stop(cfg, norm))
    for f, e in zip(free, stopped):
        z = np.abs(norm.z(f["obs"])).max(1)
        first = 1 + int(np.argmax(z[1:] > c))      # the reset's observation is the task's start
        assert z[first] > c and len(f["obs"]) > first + 1 and not f["stopped"]
        assert len(e["obs"]) == first + 1 and e["stopped"] and not e["success"]
        assert np.allclose(e["obs"], f["obs"][:first + 1])
    ch = data.chunk_episodes(stopped, H, time_in_obs=False)
    timed_out = data.chunk_episodes([{**e, "stopped": False} for e in stopped], H,
                                    time_in_obs=False)
    end = np.concatenate([np.arange(len(e["actions"])) + H >= len(e["actions"]) for e in stopped])
    assert (ch["done"] == end).all() and (ch["failed"] == end).all() and end.sum() == 2 * H
    assert not timed_out["done"].any()       # a time-out on AirPods bootstraps; a stop does not
    later = np.concatenate([np.arange(len(e["actions"])) > 0 for e in stopped])
    assert np.abs(norm.z(ch["obs"][later])).max() <= c < np.abs(norm.z(ch["next_obs"])).max()


@pytest.mark.slow
def test_online_stop_z_reaches_the_online_phase_s_collection(tmp_path):
    """--online-stop-z: the phase's rollouts are stopped (online/stopped in metrics.jsonl, the
    share of D_on's episodes); off, none is."""
    share = {}
    for c in (0.0, 1.2):                     # 1.2: under the toy's z-scores one step past reset
        run = str(tmp_path / f"c{c}")
        train.main(TINY + ["--method", "flowdpg", "--run-dir", run, "--online-stop-z", str(c)])
        share[c] = [r for r in read_metrics(run) if "online/stopped" in r][-1]["online/stopped"]
    assert share == {0.0: 0.0, 1.2: 1.0}

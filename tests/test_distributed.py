"""The data-parallel learner (distributed.py) on CPU, two gloo ranks: the ranks end with identical
weights, learn like one process with the same global batch (one learner step exactly so), and
torchrun runs the toy end to end, resumes it after a SIGKILL mid-phase exactly, refuses the
baselines, and its ranks end when it is killed."""
import copy
import json
import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from test_train import alive, children_of, poll_until, wait_gone

pytestmark = pytest.mark.slow      # every test here starts processes (gloo ranks, torchrun)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--env", "toy", "--log-every", "10", "--batch-size", "64", "--ckpt-every", "1000"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _phase(rank, world, port, out, method, n_off):
    """One rank (or the single process, world 1): the offline phase of method on toy
    demonstrations."""
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    sys.path.insert(0, ROOT)
    import distributed
    import toy_env
    import train
    from checkpoints import Logger
    from data import Normalizer, chunk_episodes, label_rewards, to_tensors
    from sarm import RewardConfig
    torch.set_num_threads(1)
    distributed.init("cpu")
    cfg, _ = train.parse_args(TINY + ["--method", method, "--n-off", str(n_off)])
    demos = toy_env.generate_demos(40, seed=3)
    norm = Normalizer.fit(demos)
    ch = chunk_episodes(demos, cfg.horizon)
    off_buf = to_tensors(ch, label_rewards(ch, None, RewardConfig(), oracle=True), norm, "cpu")
    torch.manual_seed(0)
    ag = train.make_agent(cfg, off_buf["s"].shape[1], off_buf["a"].shape[2], method)
    if world > 1:
        torch.manual_seed(1000 + rank)
    run = os.path.join(out, f"w{world}")
    os.makedirs(run, exist_ok=True)
    train.train_phase(ag, f"{method}_offline", cfg, cfg.n_off, off_buf, run,
                      Logger(os.path.join(run, "metrics.jsonl") if rank == 0 else None))
    torch.save({**{"actor." + k: v for k, v in ag.actor.state_dict().items()},
                **{"head." + k: v for k, v in ag.critic.state_dict().items()}},
               os.path.join(run, f"rank{rank}.pt"))
    distributed.shutdown()


def run_ranks(world, out, method, n_off=150):
    mp.start_processes(_phase, args=(world, free_port(), str(out), method, n_off), nprocs=world,
                       daemon=True, start_method="spawn")
    return [torch.load(os.path.join(out, f"w{world}", f"rank{r}.pt"), weights_only=True)
            for r in range(world)]


def curve(out, world, key):
    lines = [json.loads(l) for l in open(os.path.join(out, f"w{world}", "metrics.jsonl"))]
    return np.array([l[key] for l in lines if key in l])


@pytest.fixture(scope="module")
def flowdpg_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    return out, run_ranks(2, out, "flowdpg"), run_ranks(1, out, "flowdpg")


def test_two_ranks_end_with_identical_weights(flowdpg_runs):
    out, (r0, r1), (single,) = flowdpg_runs
    assert r0.keys() == r1.keys() and len(r0) > 10
    assert all(torch.equal(r0[k], r1[k]) for k in r0), [k for k in r0
                                                        if not torch.equal(r0[k], r1[k])][:3]
    assert r0.keys() == single.keys()


def test_loss_curve_matches_one_process_with_the_same_global_batch(flowdpg_runs):
    """Two ranks of 32 and one process of 64 follow the same expected gradient; they differ only in
    which samples and which noise each step draws, as two seeds of one process do.  So the tolerance
    is sampling noise: over the last half of training, the mean logged loss of the two runs may
    differ by at most 4 standard errors of that mean (estimated from the single run's step-to-step
    spread), and both must have learned (the last-half mean at most 3/4 of the first logged value:
    the curves are not flat)."""
    out = flowdpg_runs[0]
    for key in ("actor/bc", "critic/q_loss"):
        two, one = curve(out, 2, key), curve(out, 1, key)
        assert len(two) == len(one) == 15, (key, len(two), len(one))
        h = len(one) // 2
        se = one[h:].std(ddof=1) / np.sqrt(len(one) - h)
        diff = abs(two[h:].mean() - one[h:].mean())
        assert diff < 4 * np.sqrt(2) * se, (key, two[h:].mean(), one[h:].mean(), se)
        assert (two[h:].mean() < 0.75 * two[0]
                and one[h:].mean() < 0.75 * one[0]), (key, two, one)


def test_adjoint_gradient_is_averaged_over_ranks(tmp_path):
    """The adjoint-DPG gradient bypasses DDP's hooks (torch.autograd.grad); without
    distributed.average_grads the ranks drift apart, and train_phase's own check would stop the
    run."""
    r0, r1 = run_ranks(2, tmp_path, "adjoint", n_off=40)
    assert all(torch.equal(r0[k], r1[k]) for k in r0)


N_ROWS = 64                # the global batch of the exact one-step test


def _one_step(rank, world, port, out):
    """One learner step, train.update (FlowDPG's actor step at lambda_max, then the critics and
    their targets), on a fixed 64-row batch with fixed flow noise (x0, t): world 2 with each rank
    its 32 rows (train_phase's split, batch_size / world per rank), or world 1 with all 64.  Saves
    the weights and the gradients."""
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    sys.path.insert(0, ROOT)
    import functools

    import distributed
    import flowdpg
    import methods
    import toy_env
    import train
    from data import Normalizer, chunk_episodes, label_rewards, to_tensors
    from sarm import RewardConfig
    torch.set_num_threads(1)
    distributed.init("cpu")
    # grad clip out of reach: the gradients compared are the averaged ones (clipping rescales a sum
    # and a mean to the same norm, and Adam's step is invariant to the gradient's scale, so only the
    # gradients can tell)
    cfg, _ = train.parse_args(TINY + ["--method", "flowdpg", "--grad-clip", "1e6"])
    demos = toy_env.generate_demos(40, seed=3)
    norm = Normalizer.fit(demos)
    ch = chunk_episodes(demos, cfg.horizon)
    buf = to_tensors(ch, label_rewards(ch, None, RewardConfig(), oracle=True), norm, "cpu")
    torch.manual_seed(0)
    ag = train.make_agent(cfg, buf["s"].shape[1], buf["a"].shape[2], "flowdpg")
    init = {"actor": copy.deepcopy(ag.actor.state_dict()),
            "head": copy.deepcopy(ag.critic.state_dict())}
    # as train_phase
    ag.actor_fwd, ag.critic_fwd = distributed.wrap(ag.actor), distributed.wrap(ag.critic_obj)
    ag.actor.train()
    g = torch.Generator().manual_seed(5)
    mine = slice(rank * N_ROWS // world, (rank + 1) * N_ROWS // world)  # this rank's rows
    rows = torch.randperm(len(buf["s"]), generator=g)[:N_ROWS]
    x0, t = torch.randn((N_ROWS, *buf["a"].shape[1:]), generator=g), torch.rand(N_ROWS, generator=g)
    batch = {key: v[rows][mine] for key, v in buf.items()}
    # the fixed noise
    methods.flowdpg_loss = functools.partial(flowdpg.flowdpg_loss, x0=x0[mine], t=t[mine])
    m = train.update(ag, batch, cfg, cfg.n_warmup)  # step N_warmup: lambda = lambda_max
    torch.save({"init": init, "lambda": m["actor/lambda"], "distill": m["actor/distill"],
                "actor": ag.actor.state_dict(), "head": ag.critic.state_dict(),
                "actor_grad": {n: p.grad for n, p in ag.actor.named_parameters()
                               if p.grad is not None},
                "head_grad": {n: p.grad for n, p in ag.critic.named_parameters()
                              if p.grad is not None}},
               os.path.join(out, f"step_w{world}_rank{rank}.pt"))
    distributed.shutdown()


def max_diff(a, b):
    assert a.keys() == b.keys()
    return max((a[k].double() - b[k].double()).abs().max().item() for k in a)


def test_one_step_on_two_ranks_equals_one_process_on_the_whole_batch(tmp_path):
    """The exact form of the loss-curve test: one FlowDPG learner step (the actor's loss with its
    critic term, lambda > 0, through DDP(actor); the critics' Eqs. (vloss) + (qloss) through
    DDP(CriticObjective); the target EMA) on a fixed 64-row batch with fixed x0 and t.  Two ranks of
    32 rows end with the weights of one process on all 64, to 1e-6, and with its gradients, to 1e-5
    of their largest entry: the losses are means over rows, so DDP's average of the two ranks'
    32-row gradients is the 64-row gradient, float32 rounding aside.  (Adam's first step is about lr
    sign(g), whatever g's scale: the gradients are what tell a mean from a sum.)"""
    res = {}
    for world in (2, 1):
        mp.start_processes(_one_step, args=(world, free_port(), str(tmp_path)), nprocs=world,
                           daemon=True, start_method="spawn")
        res[world] = [torch.load(tmp_path / f"step_w{world}_rank{r}.pt", weights_only=True)
                      for r in range(world)]
    (r0, r1), (one,) = res[2], res[1]
    # the critic term is in the loss
    assert one["lambda"] == r0["lambda"] > 0 and one["distill"] > 0
    for part in ("actor", "head"):
        assert r0[part].keys() == r1[part].keys() == one[part].keys() and len(one[part]) > 10
        # the ranks agree exactly
        assert all(torch.equal(r0[part][k], r1[part][k]) for k in r0[part]), part
        d = max_diff(r0[part], one[part])
        assert d < 1e-6, (part, d)
        assert max_diff(one[part], one["init"][part]) > 1e-4, part  # the step moved them
        grads, grads_one = r0[f"{part}_grad"], one[f"{part}_grad"]
        assert (len(grads) == len(grads_one) > 10
                and all(torch.equal(grads[k], r1[f"{part}_grad"][k]) for k in grads))
        d, scale = max_diff(grads, grads_one), max(g.abs().max().item() for g in grads_one.values())
        assert d < 1e-5 * scale, (part, d, scale)


TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
            os.path.join(ROOT, "train.py")]
TORCHRUN_ENV = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl")


def torchrun(args, timeout=300):
    return subprocess.run(TORCHRUN + list(args), capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=TORCHRUN_ENV)


def test_torchrun_toy_with_two_rollout_workers_then_resume(tmp_path):
    run = str(tmp_path / "run")
    args = ["--env", "toy", "--n-off", "60", "--n-on", "60", "--n-sync", "20", "--eval-episodes",
            "4", "--sarm-steps", "50", "--n-demos", "40", "--log-every", "10", "--ckpt-every", "20",
            "--run-dir", run, "--async-rollouts", "--rollout-workers", "2", "--no-plots"]
    p = torchrun(args)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "[world] world size 2 (gloo)" in p.stdout
    assert p.stdout.count("rollout worker started") == 2           # rank 0 holds both workers
    for phase in ("bc_offline", "flowdpg_offline", "flowdpg_online"):
        assert f"[{phase}] actor and critic weights identical on all 2 ranks" in p.stdout
    assert "| FlowDPG (+online) |" in p.stdout and os.path.exists(os.path.join(run, "results.md"))
    assert p.stdout.count("[eval]") == 3                             # rank 0 alone evaluates
    log = [json.loads(l) for l in open(os.path.join(run, "metrics.jsonl"))]
    assert len({(l["phase"], l["step"]) for l in log}) == len(log)   # one writer: no line twice
    ckpt = torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"), weights_only=True)
    assert len(ckpt["rank_states"]) == 2 and len(ckpt["on_buf"]["s"]) > 0
    # each rank its own draws
    assert not torch.equal(ckpt["rank_states"][0]["gen"], ckpt["rank_states"][1]["gen"])
    # --resume under torchrun: every phase is found finished, the table is printed again
    p = torchrun(args + ["--resume"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert ("[flowdpg_online] resumed at step 60/60" in p.stdout
            and "| FlowDPG (+online) |" in p.stdout)
    log = [json.loads(l) for l in open(os.path.join(run, "metrics.jsonl"))]
    assert (len({(l["phase"], l["step"]) for l in log}) == len(log)
            and sum(l["phase"] == "sarm" for l in log) == 1)
    # a 2-rank checkpoint cannot be resumed by one process
    q = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), *args, "--resume"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert q.returncode != 0 and ("was written by 2 rank(s); resume it with the same number"
                                  in q.stderr), q.stderr[-2000:]


# -------------------------------------------------- torchrun killed: resume mid-phase, the watchdog
SMALL = ["--env", "toy", "--method", "flowdpg", "--n-off", "100", "--n-on", "40", "--n-sync", "20",
         "--n-warmup", "50", "--n-demos", "12", "--eval-episodes", "3", "--sarm-steps", "20",
         "--log-every", "10", "--ckpt-every", "20", "--rollout-every", "10",
         "--rollout-episodes", "2", "--batch-size", "16", "--no-plots"]


def kill_all(pids):
    for p in alive(pids):
        os.kill(p, signal.SIGKILL)


def start_torchrun(args, log):
    """torchrun in its own session (its ranks get sessions of their own: torch's SubprocessHandler),
    output to the file log."""
    return subprocess.Popen(TORCHRUN + list(args), cwd=ROOT, env=TORCHRUN_ENV, stdout=log,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def wait_for_ranks(proc, ready, log, timeout=120):
    """The PIDs of torchrun's 2 ranks once ready() holds."""
    if poll_until(proc, lambda: ready() and len(children_of(proc.pid)) == 2, timeout):
        return children_of(proc.pid)
    proc.kill()
    log.seek(0)
    raise AssertionError(f"torchrun never got ready: exit code {proc.poll()}: {log.read()[-2000:]}")


def test_torchrun_killed_mid_phase_resumes_exactly(tmp_path):
    """torchrun SIGKILLed (its process group) in the middle of the offline phase, then the same
    command with --resume: both ranks continue from the checkpoint's step (rank 0 says so; the final
    weights and every rank's generator states are those of an uninterrupted run, which they could
    not be if rank 1 had restarted its draws), every logged step appears once, and results.json, the
    saved policies and the final checkpoint (weights, optimisers, every rank's random streams) are
    bit-identical to the uninterrupted run: the toy's in-process rollouts on rank 0 are reproducible
    under a seed, and a 2-rank gloo all-reduce is a+b."""
    ref, run = str(tmp_path / "ref"), str(tmp_path / "run")
    p = torchrun(SMALL + ["--run-dir", ref])
    assert p.returncode == 0, p.stderr[-3000:]
    ck = os.path.join(run, "ckpt_flowdpg_offline.pt")
    with open(tmp_path / "killed.txt", "w+") as log:
        proc = start_torchrun(SMALL + ["--run-dir", run], log)
        ranks = []
        try:
            ranks = wait_for_ranks(proc, lambda: 0 < torch.load(ck, weights_only=True)["step"] < 60,
                                   log)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            assert wait_gone(ranks, 10) == []  # the ranks' watchdogs end them (own sessions)
        finally:
            proc.kill()
            kill_all(ranks)
    killed = torch.load(ck, weights_only=True)          # read once no rank can write it any more
    assert 0 < killed["step"] < 100 and not killed["done"], killed["step"]
    assert not os.path.exists(os.path.join(run, "results.json"))
    p = torchrun(SMALL + ["--run-dir", run, "--resume"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"[flowdpg_offline] resumed at step {killed['step']}/100" in p.stdout, p.stdout[-3000:]
    assert "[flowdpg_offline] actor and critic weights identical on all 2 ranks" in p.stdout
    rows = [json.loads(l) for l in open(os.path.join(run, "metrics.jsonl"))]
    for phase, n in (("flowdpg_offline", 100), ("flowdpg_online", 40)):
        assert [r["step"] for r in rows if r["phase"] == phase] == list(range(10, n + 1, 10)), phase
    assert [r["step"] for r in rows if r["phase"] == "sarm"] == [0]
    assert (json.load(open(os.path.join(run, "results.json")))
            == json.load(open(os.path.join(ref, "results.json"))))
    for name in ("policy_flowdpg_offline.pt", "policy_flowdpg_online.pt", "ckpt_flowdpg_offline.pt",
                 "ckpt_flowdpg_online.pt"):
        a, b = (torch.load(os.path.join(d, name), weights_only=True) for d in (run, ref))
        for part in ("actor", "head"):
            assert a[part].keys() == b[part].keys()
            assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), (name, part)
        if name.startswith("ckpt"):
            assert a["done"] and a["step"] == b["step"]
            for opt in ("opt_actor", "opt_critic"):
                sa, sb = a[opt]["state"], b[opt]["state"]
                assert sa.keys() == sb.keys() and all(torch.equal(sa[i][k], sb[i][k])
                                                      for i in sa for k in sa[i])
            assert len(a["rank_states"]) == len(b["rank_states"]) == 2
            for ra, rb in zip(a["rank_states"], b["rank_states"]):   # rank 1's draws too
                assert (torch.equal(ra["gen"], rb["gen"])
                        and torch.equal(ra["pol_gen"], rb["pol_gen"])), name
                assert torch.equal(ra["rng"]["torch"], rb["rng"]["torch"]), name


def test_torchrun_refuses_a_baseline_before_any_training(tmp_path):
    """The baselines step their own optimisers (not data-parallel): under torchrun, train.run_one
    stops before the run folder, the data or any training, with its one-line message on each rank's
    stderr."""
    run = str(tmp_path / "run")
    p = torchrun(SMALL[:2] + ["--method", "awr"] + SMALL[4:] + ["--run-dir", run], timeout=120)
    assert p.returncode != 0
    msg = ("error: under torchrun the batch size must divide by the 2 ranks (got 16) and the "
           "methods must be flow methods (bc, flowdpg, bptt, adjoint): the baselines step their "
           "own optimisers and are not data-parallel")
    lines = p.stderr.splitlines()
    assert lines.count(msg) == 2, p.stderr[-3000:]                   # one line from each rank
    assert ("[data]" not in p.stdout and "[awr_offline]" not in p.stdout
            and "SARM" not in p.stdout), p.stdout
    assert not os.path.exists(run)


def test_rank_watchdog_ends_the_ranks_when_torchrun_is_killed(tmp_path):
    """SIGKILL of the torchrun process alone (not its group; the ranks have sessions of their own
    anyway), in the middle of training: distributed.init's watchdog thread
    (rollouts.exit_with_parent, polled every 0.5 s) ends both ranks within a few seconds, instead of
    leaving them training on or waiting in a collective."""
    run = str(tmp_path / "run")
    with open(tmp_path / "out.txt", "w+") as log:
        proc = start_torchrun(SMALL + ["--n-off", "5000", "--run-dir", run], log)
        ranks = []
        try:
            ranks = wait_for_ranks(
                proc, lambda: os.path.exists(os.path.join(run, "ckpt_flowdpg_offline.pt")), log)
            proc.kill()                                  # SIGKILL, torchrun itself
            proc.wait()
            assert wait_gone(ranks, 5) == [], [open(f"/proc/{p}/cmdline").read()
                                               for p in alive(ranks)]
        finally:
            proc.kill()
            kill_all(ranks)

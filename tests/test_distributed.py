"""The data-parallel learner (distributed.py) on CPU, two gloo ranks: the ranks end with identical weights,
learn like one process with the same global batch, and torchrun runs the toy end to end and resumes it."""
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

pytestmark = pytest.mark.slow      # every test here starts processes (gloo ranks, torchrun)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--env", "toy", "--log-every", "10", "--batch-size", "64", "--ckpt-every", "1000"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _phase(rank, world, port, out, method, n_off):
    """One rank (or the single process, world 1): the offline phase of method on toy demonstrations."""
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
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
                **{"head." + k: v for k, v in ag.head.state_dict().items()}}, os.path.join(run, f"rank{rank}.pt"))
    distributed.shutdown()


def run_ranks(world, out, method, n_off=150):
    mp.start_processes(_phase, args=(world, free_port(), str(out), method, n_off), nprocs=world, daemon=True,
                       start_method="spawn")
    return [torch.load(os.path.join(out, f"w{world}", f"rank{r}.pt"), weights_only=True) for r in range(world)]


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
    assert all(torch.equal(r0[k], r1[k]) for k in r0), [k for k in r0 if not torch.equal(r0[k], r1[k])][:3]
    assert r0.keys() == single.keys()


def test_loss_curve_matches_one_process_with_the_same_global_batch(flowdpg_runs):
    """Two ranks of 32 and one process of 64 follow the same expected gradient; they differ only in which
    samples and which noise each step draws, as two seeds of one process do.  So the tolerance is sampling
    noise: over the last half of training, the mean logged loss of the two runs may differ by at most 4
    standard errors of that mean (estimated from the single run's step-to-step spread), and both must have
    learned (the last-half mean at most 3/4 of the first logged value: the curves are not flat)."""
    out = flowdpg_runs[0]
    for key in ("actor/bc", "critic/q_loss"):
        two, one = curve(out, 2, key), curve(out, 1, key)
        assert len(two) == len(one) == 15, (key, len(two), len(one))
        h = len(one) // 2
        se = one[h:].std(ddof=1) / np.sqrt(len(one) - h)
        diff = abs(two[h:].mean() - one[h:].mean())
        assert diff < 4 * np.sqrt(2) * se, (key, two[h:].mean(), one[h:].mean(), se)
        assert two[h:].mean() < 0.75 * two[0] and one[h:].mean() < 0.75 * one[0], (key, two, one)


def test_adjoint_gradient_is_averaged_over_ranks(tmp_path):
    """The adjoint-DPG gradient bypasses DDP's hooks (torch.autograd.grad); without distributed.average_grads
    the ranks drift apart, and train_phase's own check would stop the run."""
    r0, r1 = run_ranks(2, tmp_path, "adjoint", n_off=40)
    assert all(torch.equal(r0[k], r1[k]) for k in r0)


def torchrun(args, timeout=300):
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl")
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           os.path.join(ROOT, "train.py"), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=env)


def test_torchrun_toy_with_two_rollout_workers_then_resume(tmp_path):
    run = str(tmp_path / "run")
    args = ["--env", "toy", "--n-off", "60", "--n-on", "60", "--n-sync", "20", "--eval-episodes", "4",
            "--sarm-steps", "50", "--n-demos", "40", "--log-every", "10", "--ckpt-every", "20", "--run-dir", run,
            "--async-rollouts", "--rollout-workers", "2", "--no-plots"]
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
    st = torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"), weights_only=True)
    assert len(st["rank_states"]) == 2 and len(st["on_buf"]["s"]) > 0
    assert not torch.equal(st["rank_states"][0]["gen"], st["rank_states"][1]["gen"])   # each rank its own draws
    # --resume under torchrun: every phase is found finished, the table is printed again
    p = torchrun(args + ["--resume"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "[flowdpg_online] resumed at step 60/60" in p.stdout and "| FlowDPG (+online) |" in p.stdout
    log = [json.loads(l) for l in open(os.path.join(run, "metrics.jsonl"))]
    assert len({(l["phase"], l["step"]) for l in log}) == len(log) and sum(l["phase"] == "sarm" for l in log) == 1
    # a 2-rank checkpoint cannot be resumed by one process
    q = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), *args, "--resume"], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert q.returncode != 0 and "was written by 2 rank(s); resume it with the same number" in q.stderr, \
        q.stderr[-2000:]

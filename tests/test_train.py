"""train.py: a tiny real run (run folder contents), resume after a kill, bad input, bptt == adjoint
update."""
import copy
import dataclasses
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import baselines
import checkpoints
import data
import evaluate
import reports
import rollouts
import train
from dit import sample_actions
from tools import deploy_check

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--env", "toy", "--n-off", "20", "--n-on", "10", "--n-sync", "5", "--n-warmup", "5",
        "--n-demos", "12", "--eval-episodes", "3", "--sarm-steps", "20", "--log-every", "5",
        "--diag-every", "5", "--ckpt-every", "10", "--rollout-every", "5",
        "--rollout-episodes", "2", "--batch-size", "16", "--no-plots"]
# the tests that check the figures (plotting is slow)
WITH_PLOTS = [x for x in TINY if x != "--no-plots"]


def read_metrics(run):
    return [json.loads(l) for l in open(os.path.join(run, "metrics.jsonl"))]


@pytest.mark.slow
def test_smoke_run_writes_the_run_folder(tmp_path, capsys):
    run = str(tmp_path / "run")
    # every step, for lambda
    results = train.main(WITH_PLOTS + ["--log-every", "1", "--run-dir", run])
    assert list(results) == ["BC", "FlowDPG (offline)", "FlowDPG (+online)"]
    for r in results.values():
        assert set(r) == {"stage/key", "stage/gate", "stage/goal", "avg", "success", "return"}
        assert r["avg"] == pytest.approx((r["stage/key"] + r["stage/gate"] + r["stage/goal"]) / 3)
        assert 0.0 <= r["success"] <= r["stage/goal"] <= r["stage/key"] <= 1.0
    for f in ("config.json", "metrics.jsonl", "results.md", "results.csv", "results.json",
              "curves.png", "stage_coverage.png", "rollout_values.png", "toy_rollouts.png",
              "ckpt_bc_offline.pt", "ckpt_flowdpg_offline.pt", "ckpt_flowdpg_online.pt",
              "policy_flowdpg_online.pt"):
        assert os.path.getsize(os.path.join(run, f)) > 0, f
    rows = read_metrics(run)
    fd = [r for r in rows if r["phase"] == "flowdpg_offline"]
    for key in ("actor/loss", "actor/bc", "actor/distill", "actor/cons", "actor/lambda",
                "actor/proj_err", "actor/q_disc", "critic/q_loss", "critic/v_loss",
                "diag/cos_flowdpg_bptt"):
        assert any(key in r for r in fd), key
    assert [r["step"] for r in fd] == list(range(1, 21))
    # warm-up 5
    assert [r["actor/lambda"] for r in fd] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5] + [0.5] * 15)
    assert all(r["actor/lambda"] == 0.0 for r in rows if r["phase"] == "bc_offline")  # BC: lambda 0
    # BC: no critic
    assert all("critic/q_loss" not in r for r in rows if r["phase"] == "bc_offline")
    acc = [r["sarm/don_stage_acc"] for r in rows
           if r["phase"] == "flowdpg_online" and "sarm/don_stage_acc" in r]
    assert acc and all(0.0 <= x <= 1.0 for x in acc)  # SARM checked on D_on
    bc_on = [r["actor/bc_d_on"] for r in rows
             if r["phase"] == "flowdpg_online" and "actor/bc_d_on" in r]
    # L_BC on D_on's chunks, online only
    assert bc_on and all(np.isfinite(x) and x > 0 for x in bc_on)
    assert all("actor/bc_d_on" not in r for r in rows if r["phase"].endswith("offline"))
    assert "FlowDPG (+online)" in open(os.path.join(run, "results.md")).read()
    assert len({r["phase"] for r in rows}) == 4      # sarm + 3 phases
    with pytest.raises(ValueError, match="already holds a run"):
        train.main(WITH_PLOTS + ["--run-dir", run])  # nothing overwritten
    # evaluate.py policy: the saved policy, evaluated again without training, gives the same numbers
    again = evaluate.main(["policy", os.path.join(run, "policy_flowdpg_online.pt")])
    assert again["flowdpg_online"] == pytest.approx(results["FlowDPG (+online)"])
    assert os.path.exists(os.path.join(run, "eval_flowdpg_online.md"))
    # rollouts.run_setting with the run's own T, execute and x0 scale (the toy draws x0 ~ N(0, I))
    # is that evaluation
    cfg = json.load(open(os.path.join(run, "config.json")))
    same = rollouts.run_setting(os.path.join(run, "policy_flowdpg_online.pt"), 3, 0,
                                cfg["ode_steps"], cfg["execute"], 1.0)
    assert same == pytest.approx(results["FlowDPG (+online)"])
    # x0 = 2 sign(z)
    assert deploy_check.parse_setting("8:5:2c", cfg["horizon"]) == (8, 5, 2.0, True)
    assert deploy_check.parse_setting("8:5:0.5", cfg["horizon"]) == (8, 5, 0.5, False)
    for bad_setting in ("8-5", "0:0:0", f"8:{cfg['horizon'] + 1}:0", "8:0:-1", "8:0:inf", "8:0:nan",
                        "8:0:c", "8:0:1cc"):
        with pytest.raises(SystemExit, match="deploy_check: setting"):
            deploy_check.parse_setting(bad_setting, cfg["horizon"])
    bad = os.path.join(run, "corrupt.pt")
    open(bad, "wb").write(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a saved policy"):
        evaluate.main(["policy", bad])
    with pytest.raises(ValueError, match="needs an env with disturbances"):
        evaluate.main(["policy", os.path.join(run, "policy_bc_offline.pt"),
                       "--disturbance", "regrasp"])


@pytest.mark.slow
def test_methods_draw_one_batch_stream(tmp_path):
    """Paired comparison: every method draws the same mini-batches (and BC's x0, t), so FlowDPG with
    lambda_max = 0 trains the same actor as BC, bit for bit (its critic and the toy's cosine
    diagnostic, which run beside it, draw nothing from training's streams); with lambda_max > 0 it
    does not."""
    weights = {}
    for lam in ("0", "0.5"):
        run = str(tmp_path / f"lam{lam}")
        train.main(TINY + ["--method", "bc,flowdpg", "--lambda-max", lam, "--n-on", "0",
                           "--run-dir", run])
        rows = read_metrics(run)
        assert any("diag/cos_flowdpg_bptt" in r for r in rows if r["phase"] == "flowdpg_offline")
        weights[lam] = [torch.load(os.path.join(run, f"ckpt_{m}_offline.pt"),
                                   weights_only=True)["actor"] for m in ("bc", "flowdpg")]
    bc, fd0 = weights["0"]
    assert bc.keys() == fd0.keys()
    for key in bc:
        assert torch.equal(bc[key], fd0[key]), key
    bc_again, fd5 = weights["0.5"]
    # BC's run does not depend on lambda
    assert all(torch.equal(bc[key], bc_again[key]) for key in bc)
    assert max((bc[key] - fd5[key]).abs().max().item() for key in bc) > 1e-4


@pytest.mark.slow
def test_freeze_state_embed_online_keeps_only_the_state_mlp(tmp_path):
    """--freeze-state-embed-online: the online phase leaves the DiT's state MLP (s_embed) as the
    offline phase ended it, and trains everything else; the offline phase is not affected."""
    ck = {}
    for frozen in (False, True):
        run = str(tmp_path / f"frozen{frozen}")
        train.main(TINY + ["--method", "flowdpg", "--run-dir", run]
                   + ["--freeze-state-embed-online"] * frozen)
        ck[frozen] = [torch.load(os.path.join(run, f"ckpt_flowdpg_{p}.pt"),
                                 weights_only=True)["actor"] for p in ("offline", "online")]
    for frozen, (off, on) in ck.items():
        moved = {k for k in off if not torch.equal(off[k], on[k])}
        s_embed = {k for k in off if k.startswith("s_embed.")}
        assert s_embed and (moved.isdisjoint(s_embed) if frozen
                            else s_embed <= moved), (frozen, moved & s_embed)
        assert any(k.startswith("blocks.") for k in moved)
    # offline: the same
    assert all(torch.equal(ck[False][0][k], ck[True][0][k]) for k in ck[False][0])


@pytest.mark.slow
def test_resume_before_a_phase_checkpoint_logs_each_step_once(tmp_path):
    """A run killed in a phase before that phase's first checkpoint: on --resume the phase starts
    over, and the lines it had logged are not left beside the new ones."""
    run = str(tmp_path / "run")
    extra = ["--method", "flowdpg", "--ckpt-every", "1000", "--run-dir", run]
    train.main(TINY + extra)
    assert (os.path.exists(os.path.join(run, "results.md"))
            and not os.path.exists(os.path.join(run, "curves.png")))
    # as if killed before its first checkpoint
    os.remove(os.path.join(run, "ckpt_flowdpg_online.pt"))
    train.main(["--resume", "--plots", "--run-dir", run])  # the saved config; --plots may change
    steps = [r["step"] for r in read_metrics(run) if r["phase"] == "flowdpg_online"]
    assert steps == [5, 10]
    assert os.path.getsize(os.path.join(run, "curves.png")) > 0


@pytest.mark.slow
def test_resume_reports_a_finished_phase_s_saved_evaluation(tmp_path, capsys):
    """--resume --no-plots: a phase that had finished is not evaluated again (its row is the
    evaluation saved with its policy, and the policy file is not rewritten); a phase trained again
    is evaluated again.  The table is the uninterrupted run's."""
    run = str(tmp_path / "run")
    extra = ["--run-dir", run]                    # BC, then FlowDPG offline and online
    first = train.main(TINY + extra)
    assert list(first) == ["BC", "FlowDPG (offline)", "FlowDPG (+online)"]
    pol = {p: os.path.join(run, f"policy_{p}.pt")
           for p in ("bc_offline", "flowdpg_offline", "flowdpg_online")}
    mtime = {p: os.stat(f).st_mtime_ns for p, f in pol.items()}
    # as if killed before its first checkpoint
    os.remove(os.path.join(run, "ckpt_flowdpg_online.pt"))
    capsys.readouterr()
    again = train.main(TINY + extra + ["--resume"])
    out = capsys.readouterr().out
    assert again == first
    for row, p in (("BC", "bc_offline"), ("FlowDPG (offline)", "flowdpg_offline")):
        assert f"[eval] {row}: success {first[row]['success']:.0%}, return " \
               f"{first[row]['return']:.2f} (saved evaluation, {pol[p]})" in out
        assert os.stat(pol[p]).st_mtime_ns == mtime[p]
    assert out.count("saved evaluation") == 2     # the retrained online phase: evaluated
    assert os.stat(pol["flowdpg_online"]).st_mtime_ns != mtime["flowdpg_online"]
    torch.save({"actor": {}}, pol["bc_offline"])  # a policy file without its evaluation
    with pytest.raises(ValueError, match="holds no evaluation; delete it"):
        train.main(TINY + extra + ["--resume"])


def test_summarize_merges_one_method_per_folder_and_names_a_variant_by_its_config(tmp_path):
    """evaluate.py summarize RUN,RUN per seed: rows merged across folders; a repeated row with other
    results is named by the config field that differs; an identical repeat (a re-evaluated offline
    phase) is kept once; seeds checked."""
    stages = data.ENVS["toy"]("standard")["stage_names"]

    def run(name, seed, rows, **cfg):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps(
            {"env": "toy", "task": "standard", "obs": "state", "eval_episodes": 50, "seed": seed,
             "alpha": 0.25, "run_dir": str(d), **cfg}))
        (d / "results.json").write_text(json.dumps({k: {**{f"stage/{n}": x for n in stages},
                                                        "success": x, "avg": x, "return": 0.0}
                                                    for k, x in rows.items()}))
        return str(d)
    groups = [",".join([
        run(f"bc{sd}", sd, {"BC": bc}, method="bc"), run(f"fd{sd}", sd, {"FlowDPG (offline)": fd}),
        run(f"a0{sd}", sd, {"FlowDPG (offline)": a0}, alpha=0.0),
        run(f"on{sd}", sd, {"FlowDPG (offline)": fd, "FlowDPG (+online)": on}, n_on=7),
        # an online branch; seed 0's also skipped Table q2, which names no variant
        run(f"wh{sd}", sd, {"FlowDPG (offline)": fd, "FlowDPG (+online)": on - 0.1}, n_on=7,
            online_execute=0, **({"disturbance_trials": 0} if sd == 0 else {}))])
              for sd, bc, fd, a0, on in ((0, 0.2, 0.5, 0.3, 0.6), (1, 0.4, 0.4, 0.38, 0.5))]
    out = str(tmp_path / "sum")
    per_seed = evaluate.main(["summarize", *groups, "--out", out])
    assert [list(r) for r in per_seed] == [["BC", "FlowDPG (offline)",
                                            "FlowDPG (offline) [alpha=0.0]", "FlowDPG (+online)",
                                            "FlowDPG (+online) [online_execute=0]"]] * 2
    text = open(os.path.join(out, "summary.md")).read()
    assert ("| FlowDPG (offline) [alpha=0.0] | 30 / 38 | 34.0 ± 5.7 | +10 / -2 | +4.0 ± 8.5 |"
            in text)
    assert "| FlowDPG (+online) | 60 / 50 | 55.0 ± 7.1 | +40 / +10 | +25.0 ± 21.2 |" in text
    base = tmp_path / "seeds"  # summarize DIR: DIR/s<seed>/, one run each
    for sd in (0, 1):
        shutil.copytree(tmp_path / f"on{sd}", base / f"s{sd}")
    assert [list(r) for r in evaluate.main(["summarize", str(base)])] == \
        [["FlowDPG (offline)", "FlowDPG (+online)"]] * 2
    assert ("| FlowDPG (+online) | 60 / 50 | 55.0 ± 7.1 | +10 / +10 | +10.0 ± 0.0 |"
            in open(base / "summary.md").read())
    with pytest.raises(ValueError, match="one argument is one seed"):
        evaluate.main(["summarize", groups[0] + "," + groups[1].split(",")[0], "--out", out])
    with pytest.raises(ValueError, match="has the rows"):
        evaluate.main(["summarize", groups[0], groups[1].rsplit(",", 1)[0], "--out", out])
    with pytest.raises(FileNotFoundError, match="no finished run"):
        evaluate.main(["summarize", groups[0] + "," + str(tmp_path), "--out", out])
    (tmp_path / "a01" / "results.json").write_text("{truncated")
    with pytest.raises(ValueError, match="a01: config.json or results.json is not valid JSON"):
        evaluate.main(["summarize", groups[0], groups[1], "--out", out])


def test_summarize_keeps_each_online_row_s_learning_curve_per_seed(tmp_path):
    """A run's curve.json (--eval-every) goes into the seeds summary under its +online row's name,
    the control's under its own, per seed; a run without one adds none; the plot is drawn; a field
    an older run's config lacks counts as its default when a variant is named."""
    stages = data.ENVS["toy"]("standard")["stage_names"]

    def run(name, seed, rows, curve=None, **cfg):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps(
            {"env": "toy", "task": "standard", "obs": "state", "eval_episodes": 50, "seed": seed,
             "run_dir": str(d), **cfg}))
        (d / "results.json").write_text(json.dumps({k: {**{f"stage/{n}": x for n in stages},
                                                        "success": x, "avg": x, "return": 0.0}
                                                    for k, x in rows.items()}))
        if curve is not None:
            (d / "curve.json").write_text(json.dumps({"flowdpg_online": curve}))
        return str(d)
    groups = [",".join([
        run(f"bc{sd}", sd, {"BC": 0.5}),
        run(f"on{sd}", sd, {"FlowDPG (offline)": 0.6, "FlowDPG (+online)": 0.7},
            [[0, 0.6, 0.8], [8, 0.6 + sd / 10, 0.9]], online_ratio=0.5),
        # a newer run names a field the first one's config lacks, at its default: no variant
        run(f"ct{sd}", sd, {"FlowDPG (offline)": 0.6, "FlowDPG (+online)": 0.65},
            [[0, 0.6, 0.8], [8, 0.5, 0.7 + sd / 10]], online_ratio=0.0, online_x1="data")])
              for sd in (0, 1)]
    out = tmp_path / "sum"
    evaluate.main(["summarize", *groups, "--out", str(out)])
    curve = json.load(open(out / "summary.json"))["curve"]
    assert curve == {str(sd): {"FlowDPG (+online)": [[0, 0.6, 0.8], [8, 0.6 + sd / 10, 0.9]],
                               "FlowDPG (+online) [online_ratio=0.0]":
                                   [[0, 0.6, 0.8], [8, 0.5, 0.7 + sd / 10]]}
                     for sd in (0, 1)}
    assert (out / "summary_curves.png").stat().st_size > 0
    # --paired-from: the differences from the offline row and from the control, besides BC's
    evaluate.main(["summarize", *groups, "--out", str(out), "--paired-from", "FlowDPG (offline)",
                   "--paired-from", "FlowDPG (+online) [online_ratio=0.0]"])
    text = open(out / "summary.md").read()
    assert text.count("Paired difference in Overall from") == 3
    assert "| FlowDPG (+online) | +10.0 | [+10.0, +10.0] |" in text           # from the offline row
    assert "| FlowDPG (+online) | +5.0 | [+5.0, +5.0] |" in text               # from the control
    # --rename: the control shown by a name of its own, in the tables, the curves and --paired-from
    evaluate.main(["summarize", *groups, "--out", str(out), "--rename",
                   "FlowDPG (+online) [online_ratio=0.0]", "D_off only", "--paired-from",
                   "D_off only"])
    text = open(out / "summary.md").read()
    assert "| D_off only | 65 / 65 | 65.0 ± 0.0 | +15 / +15 | +15.0 ± 0.0 |" in text
    assert "online_ratio=0.0" not in text and "from D_off only" in text
    assert "| FlowDPG (+online) | +5.0 | [+5.0, +5.0] |" in text
    assert list(json.load(open(out / "summary.json"))["curve"]["1"]) == \
        ["FlowDPG (+online)", "D_off only"]
    for pair, msg in ((["AWR", "x"], "--rename 'AWR': no such row"),
                      (["BC", "FlowDPG (offline)"], "a row is already named")):
        with pytest.raises(ValueError, match=msg):
            evaluate.main(["summarize", *groups, "--out", str(out), "--rename", *pair])
    evaluate.main(["summarize", *groups, "--out", str(out), "--paired-from", "BC"])  # the first
    assert open(out / "summary.md").read().count("Paired difference in Overall from") == 1
    with pytest.raises(ValueError, match="--paired-from 'AWR': no such row"):
        evaluate.main(["summarize", *groups, "--out", str(out), "--paired-from", "AWR"])
    evaluate.main(["summarize", groups[0].split(",")[0], groups[1].split(",")[0], "--out",
                   str(tmp_path / "no_curve")])
    assert "curve" not in json.load(open(tmp_path / "no_curve" / "summary.json"))


def test_seed_summary_prints_the_paired_difference(tmp_path):
    spec = data.ENVS["toy"]("standard")
    res = lambda bc, fd: {name: {**{f"stage/{n}": x for n in spec["stage_names"]}, "success": x,
                                 "avg": x, "return": 0.0}
                          for name, x in (("BC", bc), ("FlowDPG (offline)", fd))}
    text = reports.summarize_seeds([res(0.66, 0.66), res(0.74, 0.72), res(0.58, 0.72)], spec,
                                   str(tmp_path), [0, 1, 2], 50)
    assert "| BC | 66 / 74 / 58 | 66.0 ± 8.0 |  |  |" in text
    assert "| FlowDPG (offline) | 66 / 72 / 72 | 70.0 ± 3.5 | +0 / -2 / +14 | +4.0 ± 8.7 |" in text
    assert open(tmp_path / "summary.md").read().strip() == text.strip()


@pytest.mark.slow
def test_kill_and_resume_loses_nothing(tmp_path):
    run = str(tmp_path / "run")
    args = [sys.executable, "train.py"] + TINY + ["--n-off", "400", "--ckpt-every", "50",
                                                  "--run-dir", run]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=env)
    ck = os.path.join(run, "ckpt_bc_offline.pt")
    deadline = time.time() + 120
    while not os.path.exists(ck) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = torch.load(ck, weights_only=True)["step"]
    assert 0 < killed_at < 400
    out = subprocess.run(args + ["--resume"], cwd=ROOT, capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert f"[bc_offline] resumed at step {killed_at}/400" in out.stdout
    steps = [r["step"] for r in read_metrics(run) if r["phase"] == "bc_offline"]
    assert steps == sorted(set(steps)) and steps[-1] == 400 and 5 in steps  # no gaps, no repeats
    assert os.path.exists(os.path.join(run, "results.md"))


@pytest.mark.parametrize("argv,msg", [
    (["--env", "nope"], "invalid choice: 'nope'"),
    (["--method", "ddpg"], "unknown method 'ddpg': choose from bc, flowdpg"),
    (["--method", "bc,nope"], "unknown method 'nope'"),
    (["--n-off", "-3"], "--n-off must be positive, got -3"),
    (["--alpha", "nan"], "--alpha must be finite, alpha >= 0; got nan"),
    (["--lr-actor", "-1"], "--lr-actor must be finite, lr_actor > 0; got -1.0"),
    (["--lambda-max", "1.5"], "0 <= lambda_max <= 1; got 1.5"),
    (["--tau", "1"], "0 < tau < 1; got 1.0"),
    (["--gamma", "0"], "0 < gamma <= 1; got 0.0"),
    (["--rho", "0"], "0 < rho <= 1; got 0.0"),
    (["--r-fail", "inf"], "--r-fail must be finite; got inf"),
    (["--dsrl-noise-scale", "0"], "dsrl_noise_scale > 0; got 0.0"),
    (["--pld-scale", "0"], "pld_scale > 0; got 0.0"),
    (["--rlt-beta", "-1"], "rlt_beta >= 0; got -1.0"),
    (["--obs", "relative"], "--obs is for --env airpods"),
    (["--max-steps", "50"], "--max-steps is for --env airpods"),
    (["--demo-disturbed", "4"], "--demo-disturbed is for --env airpods"),
    (["--env", "airpods", "--demo-disturbed", "-1"], "--demo-disturbed must be >= 0, got -1"),
    (["--sarm-disturbed", "4"], "--sarm-disturbed is for --env airpods"),
    (["--online-x1", "policy"], "--online-x1 policy needs --online-bc-rows d_off"),
    (["--env", "airpods", "--obs", "pixels"], "invalid choice: 'pixels'"),
    (["--device", "cuda:7"], "CUDA is not available")])
def test_bad_cli_input_gets_one_line_message(argv, msg, capsys):
    """In process (a python start re-imports torch, which is slow); the next test runs the command
    line itself."""
    if "cuda" in argv[-1] and torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(SystemExit) as e:
        train.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and msg in err, err


@pytest.mark.slow
def test_bad_cli_input_from_the_command_line(tmp_path):
    """python train.py with a bad flag: exit 2, one line, no traceback, and no run folder made."""
    run = str(tmp_path / "run")
    out = subprocess.run([sys.executable, "train.py", "--n-off", "-3", "--run-dir", run], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1] == \
        "train.py: error: --n-off must be positive, got -3 (see python train.py --help)"
    assert not os.path.exists(run)


def test_paper_hyperparameters_and_reward_ablations_have_flags():
    cfg, _ = train.parse_args(["--tau", "0.8", "--gamma", "0.95", "--rho", "0.01", "--beta-stage",
                               "2", "--r-success", "3", "--r-fail", "-2", "--weight-decay", "0",
                               "--grad-clip", "5", "--no-progress", "--no-terminal"])
    assert ((cfg.tau, cfg.gamma, cfg.rho, cfg.weight_decay, cfg.grad_clip)
            == (0.8, 0.95, 0.01, 0.0, 5.0))
    r = train.sarm_rcfg(cfg)
    assert (r.beta_stage, r.r_success, r.r_fail) == (2.0, 3.0, -2.0)
    assert (r.use_progress, r.use_stage, r.use_terminal) == (False, True, False)
    ag = train.make_agent(cfg, 5, 2, "flowdpg")
    assert (ag.opt_actor.param_groups[0]["weight_decay"] == 0.0
            == ag.opt_critic.param_groups[0]["weight_decay"])


def test_dsrl_noise_scale_flag_bounds_the_deployed_noise():
    """--dsrl-noise-scale reaches DSRL's noise actor: pi_w(s) = scale tanh(MLP(s)) is at +-scale
    where tanh is saturated, and the deployed chunk is the frozen flow's ODE from that noise."""
    cfg, _ = train.parse_args(["--env", "toy", "--dsrl-noise-scale", "0.5"])
    base = train.make_agent(cfg, 5, 2, "bc").actor
    ag = train.make_agent(cfg, 5, 2, "dsrl", base=base)
    assert ag.bcfg.dsrl_noise_scale == 0.5
    # saturate tanh: every coordinate +0.5
    torch.nn.init.constant_(ag.modules["noise_actor"][-1].bias, 50.0)
    s = torch.randn(3, 5)
    w = baselines.dsrl_noise(ag.actor, ag.modules, s, ag.bcfg)
    assert w.shape == (3, cfg.horizon, 2) and torch.allclose(w, torch.full_like(w, 0.5))
    chunk = baselines.sample_chunk("dsrl", ag.actor, ag.modules, s, torch.randn_like(w),
                                   cfg.ode_steps, ag.bcfg)
    assert torch.allclose(chunk, sample_actions(base, s, cfg.ode_steps, x0=w), atol=1e-6)
    assert (train.parse_args(["--env", "toy"])[0].dsrl_noise_scale
            == baselines.BaselineConfig().dsrl_noise_scale == 1.0)


def test_pld_scale_and_rlt_beta_flags_reach_the_adapters():
    """--pld-scale bounds PLD's deployed residual at +-xi where tanh is saturated (the chunk is the
    frozen ODE's plus xi); --rlt-beta reaches RLT's anchor weight.  The defaults are
    BaselineConfig's."""
    cfg, _ = train.parse_args(["--env", "toy", "--pld-scale", "0.02", "--rlt-beta", "3"])
    base = train.make_agent(cfg, 5, 2, "bc").actor
    pld = train.make_agent(cfg, 5, 2, "pld", base=base)
    assert pld.bcfg.pld_scale == 0.02 and pld.bcfg.rlt_beta == 3.0
    # saturate tanh: every coordinate +xi
    torch.nn.init.constant_(pld.modules["residual"][-1].bias, 50.0)
    s, x0 = torch.randn(3, 5), torch.zeros(3, cfg.horizon, 2)
    a_base = sample_actions(base, s, cfg.ode_steps, x0=x0)
    chunk = baselines.sample_chunk("pld", pld.actor, pld.modules, s, x0, cfg.ode_steps, pld.bcfg)
    assert torch.allclose(chunk, (a_base + 0.02).clamp(-1, 1), atol=1e-6)
    rlt = train.make_agent(cfg, 5, 2, "rlt", base=base)
    assert rlt.bcfg.rlt_beta == 3.0
    defaults = train.parse_args(["--env", "toy"])[0]
    assert ((defaults.pld_scale, defaults.rlt_beta)
            == (baselines.BaselineConfig().pld_scale, baselines.BaselineConfig().rlt_beta)
            == (0.1, 0.1))


@pytest.mark.slow
def test_dsrl_check_measures_the_noise_bound_and_evaluates_bc_as_the_run_did(tmp_path):
    """tools/dsrl_check.py on a tiny DSRL run: ||pi_w(s)|| within its bound scale sqrt(H A), and its
    "x0 ~ N(0, I)" row is the run's own BC row (the toy deploys from x0 ~ N(0, I): same policy,
    noise draws and episodes)."""
    from tools import dsrl_check
    run = str(tmp_path / "run")
    res = train.main(TINY + ["--method", "dsrl", "--dsrl-noise-scale", "0.5", "--run-dir", run])
    norms, rows = dsrl_check.main([run, "--episodes", "3", "--scales", "0.5", "3"])
    cfg, _ = train.parse_args(TINY)
    bound = 0.5 * (cfg.horizon * 2) ** 0.5
    assert set(norms) == {"dsrl_offline", "dsrl_online"}
    assert all(0 < med <= mx <= bound + 1e-4 and n >= 2 for med, mx, n in norms.values()), norms
    assert list(rows) == ["x0 = 0", "x0 ~ N(0, I)", "x0 = 0.5 sign(N(0, I))",
                          "x0 = 3 sign(N(0, I))"]
    assert rows["x0 ~ N(0, I)"] == res["BC"]
    with pytest.raises(SystemExit):                          # no BC policy in the folder
        dsrl_check.main([str(tmp_path)])
    open(os.path.join(run, "metrics.jsonl"), "w").write("")  # no DSRL steps: refused in one line
    with pytest.raises(SystemExit):
        dsrl_check.main([run])


class _Crafted:
    """Unpickling this object creates a marker file: what a malicious policy file could do."""
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_file_cannot_run_code(tmp_path):
    marker = str(tmp_path / "pwned")
    for name in ("policy_x.pt", "ckpt_x.pt"):
        torch.save({"actor": _Crafted(marker), "config": {}}, str(tmp_path / name))
    with pytest.raises(ValueError, match="is refused: it holds objects other than tensors") as e:
        evaluate.main(["policy", str(tmp_path / "policy_x.pt")])
    assert "\n" not in str(e.value)
    cfg, _ = train.parse_args(["--env", "toy"])
    with pytest.raises(ValueError, match="is refused") as e:
        checkpoints.load_ckpt(str(tmp_path / "ckpt_x.pt"), train.make_agent(cfg, 5, 2, "bc"))
    assert "delete" in str(e.value) and "\n" not in str(e.value)
    assert not os.path.exists(marker)


def test_bptt_and_adjoint_updates_agree():
    cfg, _ = train.parse_args(["--env", "toy", "--n-warmup", "0"])
    torch.manual_seed(0)
    a1 = train.make_agent(cfg, 5, 2, "bptt")
    with torch.no_grad():
        for p in a1.actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    a0, a2 = copy.deepcopy(a1), copy.deepcopy(a1)
    a2.method = "adjoint"
    g = torch.Generator().manual_seed(0)
    b = {"s": torch.randn(16, 5, generator=g), "a": torch.randn(16, 8, 2, generator=g),
         "r": torch.randn(16, generator=g), "s_next": torch.randn(16, 5, generator=g),
         "done": torch.zeros(16)}
    for ag in (a1, a2):
        torch.manual_seed(1)                     # same x0 and t draws
        m = train.update(ag, b, cfg, 1)
        assert m["actor/lambda"] == 0.5
    for p1, p2 in zip(a1.actor.parameters(), a2.actor.parameters()):
        torch.testing.assert_close(p1, p2, rtol=1e-4, atol=1e-6)
    assert max((p1 - p0).abs().max()
               for p1, p0 in zip(a1.actor.parameters(), a0.actor.parameters())) > 1e-5


def test_stage_time_progress_labels():
    phi = data.stage_time_progress([0, 0, 1, 1, 1, 2], n_stages=2)
    assert phi == pytest.approx([0.0, 0.25, 0.5, 0.5 + 1 / 6, 0.5 + 2 / 6, 1.0])


@pytest.mark.slow
def test_airpods_is_wired_into_the_trainer(tmp_path, monkeypatch):
    run = str(tmp_path / "run")
    res = train.main(["--env", "airpods", "--n-demos", "3", "--n-off", "6", "--n-on", "4",
                      "--online-episodes", "0", "--eval-every", "0", "--rollout-every", "4",
                      "--rollout-episodes", "1", "--eval-episodes", "1",
                      "--sarm-steps", "10", "--log-every", "2", "--ckpt-every", "4",
                      "--batch-size", "8", "--disturbance-trials", "2", "--execute", "5",
                      "--max-steps", "40", "--run-dir", run, "--data-dir", str(tmp_path / "data")])
    assert list(res) == ["BC", "FlowDPG (offline)", "FlowDPG (+online)"]
    # every episode stops at 40 steps
    cfg, _ = train.parse_args(["--env", "airpods", "--max-steps", "40"])
    env, dist = data.env_spec(cfg)["make"](), data.env_spec(cfg)["make_disturbed"]("reopen")
    default = data.env_spec(train.parse_args(["--env", "airpods"])[0])["make"]()
    assert tuple(e.unwrapped.max_steps for e in (env, dist, default)) == (40, 40, 600)
    # evaluate.py disturbances reuses it
    assert json.load(open(os.path.join(run, "config.json")))["max_steps"] == 40
    assert len([k for k in res["BC"] if k.startswith("stage/")]) == 8
    assert os.path.exists(tmp_path / "data" / "airpods_demos_easy_n3.npz")  # the preset's task
    assert os.path.exists(os.path.join(run, "ckpt_flowdpg_online.pt"))
    # tools.airpods_critic_check --refit: a fresh critic of the asked settings on D_off and the D_on
    # the run kept; D_off rebuilt as train.py built it (SARM trained again gives the same labels)
    import critic_refit
    from tools import airpods_critic_check as acc
    cfg, norm, _, _, saved = checkpoints.load_run(run, "flowdpg_online")
    sets = acc.parse_critic_sets(["critic_layer_norm=true", "critic_ensemble=3", "tau=0.9"])
    assert sets == {"critic_layer_norm": True, "critic_ensemble": 3, "tau": 0.9}
    seen = []
    spy = lambda off, on, *a: seen.append((len(off["r"]), on and len(on["r"]))) or \
        train.mixed_batch(off, on, *a)
    monkeypatch.setattr(critic_refit, "mixed_batch", spy)
    head = acc.refit_head(run, cfg, norm, 3, sets)
    n_on = len(torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"),
                          weights_only=True)["on_buf"]["r"])
    n_off = len(data.chunk_episodes(data.offline_demos(cfg), cfg.horizon,
                                    data.env_spec(cfg)["time_in_obs"])["done"])
    assert seen == [(n_off, n_on)] * 3 and n_on > 0
    assert len(head.q_nets()) == 3 and any(isinstance(m, torch.nn.LayerNorm) for m in head.q1)
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in saved.q1)
    seen.clear()
    acc.refit_head(run, cfg, norm, 2, {"online_ratio": 0.0})
    assert seen == [(n_off, None)] * 2
    for bad in (["alpha=0.1"], ["critic_layer_norm=yes"], ["tau"]):
        with pytest.raises(ValueError, match="--critic-set"):
            acc.parse_critic_sets(bad)
    # Table main_airpods' layout
    head = open(os.path.join(run, "results.md")).read().splitlines()[2]
    assert head.split("|")[1:-1][-4:] == [" place case ", " Overall ", " Avg ", " return "]
    assert os.path.getsize(os.path.join(run, "policy_rollout.gif")) > 0
    # Table q2_disturbance: 4 families x (offline, +online), 2 trials each
    dist = json.load(open(os.path.join(run, "disturbance.json")))
    assert list(dist) == ["regrasp", "reopen", "reinsert", "adapt_grasp"]
    for fam in dist.values():
        assert set(fam) == {"Offline", "+Online"}
        for r in fam.values():
            assert 0 <= r["n_recovered"] <= r["n_fired"] <= 2
    text = open(os.path.join(run, "disturbance.md")).read()
    assert "Re-grasp (object replaced in tray)" in text and "| Offline | +Online | Δ |" in text
    again = evaluate.main(["disturbances", run, "--trials", "2"])   # later, from the saved run
    assert again["reopen"]["Offline"]["n_fired"] == dist["reopen"]["Offline"]["n_fired"]
    assert list(again["reopen"]) == ["BC", "Offline", "+Online"]  # every saved policy, BC too
    os.remove(os.path.join(run, "policy_flowdpg_online.pt"))      # a run of offline phases only
    os.remove(os.path.join(run, "policy_flowdpg_offline.pt"))
    bc_only = evaluate.main(["disturbances", run, "--trials", "2"])
    assert list(bc_only["reopen"]) == ["BC"]
    assert [bc_only["reopen"]["BC"][k]
            for k in ("n_fired", "n_recovered", "success", "avg", "return")] == \
        [again["reopen"]["BC"][k] for k in ("n_fired", "n_recovered", "success", "avg", "return")]
    assert "| BC | Δ |" in open(os.path.join(run, "disturbance.md")).read()
    os.remove(os.path.join(run, "policy_bc_offline.pt"))
    with pytest.raises(FileNotFoundError, match="holds none of policy_bc_offline.pt"):
        evaluate.main(["disturbances", run])


@pytest.mark.slow
def test_relative_observations_reach_data_env_and_policy(tmp_path, capsys):
    """--obs relative: the demonstrations get relative_features appended to their stored states (the
    file keeps the 48), the evaluation env observes the same 97 numbers, and the policy is built for
    them."""
    import airpods_env as E
    from checkpoints import load_policy
    eps = data.airpods_demo_episodes(2, 0, str(tmp_path / "data"), "easy", obs="relative")
    plain = data.airpods_demo_episodes(2, 0, str(tmp_path / "data"), "easy")
    assert eps[0]["obs"].shape[1] == E.OBS_DIM + E.REL_DIM and plain[0]["obs"].shape[1] == E.OBS_DIM
    np.testing.assert_array_equal(eps[0]["obs"][:, :E.OBS_DIM], plain[0]["obs"])
    np.testing.assert_array_equal(eps[1]["obs"][:, E.OBS_DIM:],
                                  E.relative_features(plain[1]["obs"]))
    o, _ = data.ENVS["airpods"]("easy", "relative")["make"]().reset(seed=0)
    assert o.shape == (E.OBS_DIM + E.REL_DIM,)
    run = str(tmp_path / "run")
    res = train.main(["--env", "airpods", "--obs", "relative", "--method", "bc", "--n-demos", "2",
                      "--n-off", "4", "--eval-episodes", "1", "--sarm-steps", "5",
                      "--batch-size", "8", "--disturbance-trials", "0", "--max-steps", "40",
                      "--no-plots", "--run-dir", run, "--data-dir", str(tmp_path / "data")])
    assert list(res) == ["BC"]
    cfg, norm, actor = load_policy(os.path.join(run, "policy_bc_offline.pt"))
    assert (cfg.obs == "relative"
            and len(norm.obs_mean) == actor.cfg.state_dim == E.OBS_DIM + E.REL_DIM)
    # tools/online_data_check.py on this run: the demonstrations' row, then both execute lengths'
    # two window kinds
    from tools import online_data_check
    ep = [{"actions": np.zeros((3, 1))}, {"actions": np.zeros((2, 1))}]
    np.testing.assert_array_equal(online_data_check.window_starts(ep), [0, 1, 2, 0, 1])
    z = np.array([[0.0, 12.0], [11.0, 0.0], [0.0, 0.0], [0.0, 30.0]])
    shares = online_data_check.far_shares(z, np.array([True, False, False, False]), 10)
    assert [v[0] for v in shares.values()] == [1.0, 2 / 3, 3 / 4]
    np.testing.assert_allclose(shares["failed episodes"][1], [1 / 3, 1 / 3])
    online_data_check.main([run, "--phase", "bc_offline", "--episodes", "1", "--n", "16"])
    rows = [l for l in capsys.readouterr().out.splitlines() if l.startswith("| D_")]
    assert len(rows) == 5 and rows[0].startswith("| D_off (demonstrations) | all |")
    assert [r.split(" | ")[0] for r in rows[1:]] == \
        ["| D_on, execute 5 of H 10"] * 2 + ["| D_on, execute 10 of H 10"] * 2
    assert all(0 < float(r.split(" | ")[2]) < 1e6 for r in rows)  # L_BC, finite
    with pytest.raises(ValueError, match="the toy has one observation"):
        data.ENVS["toy"]("standard", "relative")


@pytest.mark.slow
def test_async_rollout_worker_delivers_and_is_restarted_when_it_dies(capsys):
    cfg, _ = train.parse_args(["--env", "toy", "--rollout-episodes", "2"])
    demos = data.ENVS["toy"]("standard")["demos"](4, 0, "data")
    norm = data.Normalizer.fit(demos)
    ag = train.make_agent(cfg, 5, 2, "flowdpg")
    w = rollouts.RolloutWorker(cfg, norm, ag.actor, seed0=123)
    try:
        eps = w.poll(block=True, timeout=120)
        assert len(eps) >= 2 and all(e["actions"].shape[1] == 2 for e in eps)
        w.proc.kill()
        w.proc.join()
        more = w.poll(block=True, timeout=120)             # restarted, and delivering again
        assert w.restarts == 1 and w.proc.is_alive() and len(more) >= 2
        assert "rollout worker died" in capsys.readouterr().out
    finally:
        w.stop()


@pytest.mark.slow
def test_online_phase_with_async_worker(tmp_path, monkeypatch):
    """--async-rollouts: D_on holds exactly the episodes the worker delivered (the checkpoint's
    n_eps and on_buf), and each sync (steps 5 and 10) sends the worker the policy's weights of that
    step, not the offline ones."""
    polled, synced = [], []
    poll, sync = rollouts.RolloutWorker.poll, rollouts.RolloutWorker.sync

    def spy_poll(self, *a, **kw):
        eps = poll(self, *a, **kw)
        polled.extend(eps)
        return eps

    def spy_sync(self, actor):
        synced.append({k: v.detach().clone() for k, v in actor.state_dict().items()})
        return sync(self, actor)
    monkeypatch.setattr(rollouts.RolloutWorker, "poll", spy_poll)
    monkeypatch.setattr(rollouts.RolloutWorker, "sync", spy_sync)
    run = str(tmp_path / "run")
    res = train.main(TINY + ["--async-rollouts", "--run-dir", run])
    rows = read_metrics(run)
    assert "FlowDPG (+online)" in res
    assert [r["step"] for r in rows if r["phase"] == "flowdpg_online"][-1] == 10
    ck = torch.load(os.path.join(run, "ckpt_flowdpg_online.pt"), weights_only=True)
    offline = torch.load(os.path.join(run, "ckpt_flowdpg_offline.pt"), weights_only=True)["actor"]
    same = lambda a, b: all(torch.equal(a[k], b[k]) for k in a)
    assert len(synced) == 2                                              # N_sync 5 of 10 steps
    assert not same(synced[0], offline) and not same(synced[1], synced[0])
    # the last sync is at step 10
    assert same(synced[1], ck["actor"]) and same(ck["deployed"], ck["actor"])
    assert not same(ck["deployed"], offline)
    assert ck["n_eps"] == len(polled) >= 2 and len({e["seed"] for e in polled}) == len(polled)
    chunks = data.chunk_episodes(polled, 8)  # TINY's horizon: the toy's 8
    norm = data.Normalizer(**{k: v.numpy() for k, v in
                              torch.load(os.path.join(run, "policy_flowdpg_online.pt"),
                                         weights_only=True)["normalizer"].items()})
    assert ck["on_buf"]["s"].shape == (len(chunks["obs"]), 5)
    assert torch.equal(ck["on_buf"]["s"],
                       torch.as_tensor(norm.obs(chunks["obs"]), dtype=torch.float32))


@pytest.mark.slow
def test_two_rollout_workers_both_deliver_and_a_killed_one_is_restarted(capsys):
    cfg, _ = train.parse_args(["--env", "toy", "--rollout-episodes", "1", "--rollout-workers", "2"])
    assert cfg.rollout_workers == 2
    demos = data.ENVS["toy"]("standard")["demos"](4, 0, "data")
    norm = data.Normalizer.fit(demos)
    ag = train.make_agent(cfg, 5, 2, "flowdpg")
    ws = [rollouts.RolloutWorker(cfg, norm, ag.actor, seed0=123 + 50_000_000 * i) for i in range(2)]
    try:
        seeds = [{e["seed"] for e in w.poll(block=True, timeout=120)} for w in ws]
        assert all(seeds) and not seeds[0] & seeds[1]  # both deliver, on their own seeds
        assert min(seeds[1]) >= 50_000_000 > max(seeds[0])
        ws[1].proc.kill()
        ws[1].proc.join()
        more = ws[1].poll(block=True, timeout=120)
        assert ws[1].restarts == 1 and ws[0].restarts == 0 and len(more) >= 1
        assert "rollout worker died" in capsys.readouterr().out
    finally:
        for w in ws:
            w.stop()


def children_of(pid):
    """PIDs of the live processes whose parent is pid (from /proc)."""
    out = []
    for d in os.listdir("/proc"):
        try:
            stat = open(f"/proc/{d}/stat").read()
        except (OSError, ValueError):
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if d.isdigit() and int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(d))
    return out


def alive(pids):
    """Those of pids still running (zombies count as gone)."""
    out = []
    for p in pids:
        try:
            stat = open(f"/proc/{p}/stat").read()
        except OSError:
            continue
        if stat[stat.rindex(")") + 2] != "Z":
            out.append(p)
    return out


def wait_gone(pids, timeout=15):
    """The pids that are still alive (not zombies) after up to timeout seconds."""
    deadline = time.time() + timeout
    while alive(pids) and time.time() < deadline:
        time.sleep(0.05)
    return alive(pids)


def poll_until(proc, cond, timeout=300):
    """True as soon as cond() holds, polled every 10 ms (an exception counts as not yet: a
    checkpoint being replaced right now); False once proc has ended or the time is up."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            if cond():
                return True
        except Exception:
            pass
        time.sleep(0.01)
    return False


def _kill_when(proc, ck, lo, hi, log, timeout=600):
    """SIGKILL proc once checkpoint ck holds a step in (lo, hi); returns that step and the PIDs of
    proc's children at the moment of the kill."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if os.path.exists(ck):
            try:
                step = torch.load(ck, weights_only=True)["step"]
            except Exception:                    # being replaced right now
                step = None
            if step is not None and lo < step < hi:
                children = children_of(proc.pid)
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                return step, children
        time.sleep(0.05)
    proc.kill()
    log.seek(0)
    raise AssertionError(f"{ck} never reached a step in ({lo}, {hi}); exit code {proc.poll()}: "
                         f"{log.read()[-500:]}")


@pytest.mark.slow
def test_airpods_kill_in_offline_and_online_phase_and_resume(tmp_path):
    """AirPods, tiny: SIGKILL in the offline phase, resume; SIGKILL in the online phase (async
    worker), resume; the run ends with every logged step exactly once and the online buffer carried
    over."""
    run = str(tmp_path / "run")
    args = [sys.executable, "train.py", "--env", "airpods", "--method", "flowdpg", "--n-demos", "3",
            "--n-off", "300", "--n-on", "200", "--online-episodes", "0", "--eval-every", "0",
            "--async-rollouts", "--n-sync", "50", "--rollout-episodes", "1",
            "--eval-episodes", "1", "--sarm-steps", "10", "--log-every", "10", "--ckpt-every", "20",
            "--batch-size", "8", "--horizon", "4", "--execute", "2", "--disturbance-trials", "0",
            "--max-steps", "40", "--run-dir", run, "--data-dir", str(tmp_path / "data")]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    # files, not pipes: nothing blocks
    logs = [open(tmp_path / f"out{i}.txt", "w+") for i in range(2)]
    popen = lambda extra, log: subprocess.Popen(args + extra, cwd=ROOT, stdout=log,
                                                stderr=subprocess.STDOUT, text=True, env=env)
    k_off, _ = _kill_when(popen([], logs[0]), os.path.join(run, "ckpt_flowdpg_offline.pt"),
                          0, 300, logs[0])
    ck_on = os.path.join(run, "ckpt_flowdpg_online.pt")
    k_on, children = _kill_when(popen(["--resume"], logs[1]), ck_on, 0, 200, logs[1])
    logs[1].seek(0)
    text = logs[1].read()
    assert f"[flowdpg_offline] resumed at step {k_off}/300" in text
    worker_pid = int(text.split("[online] rollout worker started (pid ")[1].split(";")[0])
    assert worker_pid in children                 # it was alive at the kill
    assert wait_gone(children, timeout=15) == []  # the worker and multiprocessing's tracker end too
    n_eps_killed = torch.load(ck_on, weights_only=True)["n_eps"]
    out = subprocess.run(args + ["--resume"], cwd=ROOT, capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert f"[flowdpg_online] resumed at step {k_on}/200" in out.stdout
    rows = read_metrics(run)
    for phase, n in (("flowdpg_offline", 300), ("flowdpg_online", 200)):
        steps = [r["step"] for r in rows if r["phase"] == phase]
        assert steps == list(range(10, n + 1, 10)), phase                    # no gaps, no repeats
    final = torch.load(ck_on, weights_only=True)
    assert final["done"] and final["n_eps"] >= n_eps_killed > 0
    assert len(final["on_buf"]["s"]) > 0
    assert (os.path.exists(os.path.join(run, "results.md"))
            and os.path.exists(os.path.join(run, "policy_rollout.gif")))


def _kill_at(proc, cond, what, timeout=300):
    """SIGKILL proc as soon as cond() holds."""
    if poll_until(proc, cond, timeout):
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        return
    proc.kill()
    raise AssertionError(f"never killed {what}: exit code {proc.poll()}")


def reference_run(tmp_path, argv):
    """train.py with argv run to its end in tmp_path/ref (one torch thread); returns the command
    line, the environment and the folders (cmd(run, *extra), env, ref, run) for a second run to
    interrupt and resume."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = lambda run, *extra: [sys.executable, "train.py", *argv, "--run-dir", run, *extra]
    ref, run = str(tmp_path / "ref"), str(tmp_path / "run")
    out = subprocess.run(cmd(ref), cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    return cmd, env, ref, run


@pytest.mark.slow
def test_resume_after_three_kills_is_exact(tmp_path):
    """The toy with in-process rollouts is deterministic under a seed: killed (SIGKILL) mid-offline,
    between the offline and online phase, and mid-online, and resumed each time, it ends with the
    same results.json and the same final weights as an uninterrupted run."""
    argv = TINY + ["--n-off", "120", "--n-on", "60", "--ckpt-every", "20", "--rollout-every", "10"]
    cmd, env, ref, run = reference_run(tmp_path, argv)
    ck = lambda phase: os.path.join(run, f"ckpt_{phase}.pt")
    step = lambda phase: torch.load(ck(phase), weights_only=True)
    kills = [("mid-offline", lambda: 0 < step("flowdpg_offline")["step"] < 120),
             ("between phases", lambda: step("flowdpg_offline")["done"]
                                        and not os.path.exists(ck("flowdpg_online"))),
             ("mid-online", lambda: 0 < step("flowdpg_online")["step"] < 60)]
    for i, (what, cond) in enumerate(kills):
        proc = subprocess.Popen(cmd(run, *(["--resume"] if i else [])), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        _kill_at(proc, cond, what)
    assert not os.path.exists(os.path.join(run, "results.json"))
    out = subprocess.run(cmd(run, "--resume"), cwd=ROOT, capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert "[flowdpg_online] resumed at step" in out.stdout
    assert (json.load(open(os.path.join(run, "results.json")))
            == json.load(open(os.path.join(ref, "results.json"))))
    for name in ("policy_bc_offline.pt", "policy_flowdpg_offline.pt", "policy_flowdpg_online.pt"):
        a, b = (torch.load(os.path.join(d, name), weights_only=True) for d in (run, ref))
        for part in ("actor", "head"):
            for k in a[part]:
                assert torch.equal(a[part][k], b[part][k]), (name, part, k)


@pytest.mark.slow
def test_tables_all_run_every_method_and_share_the_full_rows(tmp_path):
    """tables.py --table all trains BC, the seven baselines and FlowDPG on the same data (tiny
    sizes) and writes Table main_airpods' layout with family headings, the ablation and the reward
    table; their "full" rows are the main table's FlowDPG run, and a FlowDPG-only run of the same
    flags and seed (the ablation table run alone) is that very run: same rows, same weights."""
    import tables
    tiny = TINY + ["--n-off", "12", "--n-on", "6"]
    text = tables.main(["--table", "all", "--seeds", "0", "--run-dir", str(tmp_path / "all")]
                       + tiny)
    first = lambda t: [l.split("|")[1].strip() for l in t.splitlines() if l.startswith("| ")]
    rows = first(text)
    assert rows[:14] == ["method", "BC (base)", "*Value-conditioning*", "RA-BC", "AWR", "RECAP",
                         "*Auxiliary-module adaptation*", "DSRL", "PLD", "RLT", "*Critic-gradient*",
                         "QAM", "FlowDPG (offline)", "FlowDPG (+online)"]
    assert first(open(tmp_path / "all" / "table_ablation.md").read())[1:] == \
        ["FlowDPG (full)", "w/o L_cons", "w/o adaptive shift", "w/o both"]
    assert first(open(tmp_path / "all" / "table_reward.md").read())[1:] == \
        ["full reward", "w/o progress", "w/o stage", "w/o terminal"]
    main, abl, rew = (json.load(open(tmp_path / "all" / f"table_{t}.json"))["results"][0]
                      for t in ("main", "ablation", "reward"))
    assert abl["FlowDPG (full)"] == rew["full reward"] == main["FlowDPG (+online)"]
    assert set(main["DSRL"]) >= {"success", "avg", "stage/goal"}
    # one run per family, one per variant; no "full" runs
    runs = {d: json.load(open(tmp_path / "all" / d / "s0" / "config.json"))
            for d in os.listdir(tmp_path / "all") if os.path.isdir(tmp_path / "all" / d)}
    assert {d: c["method"] for d, c in runs.items() if c["method"] != "flowdpg"} == \
        {"critic_gradient": "qam,flowdpg", "auxiliary_module": "bc,dsrl,pld,rlt",
         "value_conditioning": "rabc,awr,recap"}
    assert len(runs) == 9 and {c["ode_steps"] for c in runs.values()} == {4}  # the toy-table preset
    run = tmp_path / "all" / "auxiliary_module" / "s0"
    bc = torch.load(run / "policy_bc_offline.pt", weights_only=True)["actor"]
    for m in ("dsrl", "pld", "rlt"):  # frozen-base baselines: the base is BC's, unchanged
        pol = torch.load(run / f"policy_{m}_online.pt", weights_only=True)
        assert pol["method"] == m and all(torch.equal(bc[k], pol["actor"][k]) for k in bc)
    with pytest.raises(ValueError, match="is a dsrl policy"):
        evaluate.main(["policy", str(run / "policy_dsrl_online.pt")])
    cfgs = [json.load(open(tmp_path / "all" / d / "s0" / "config.json"))
            for d in ("w_o_L_cons", "w_o_both", "w_o_stage")]
    assert (cfgs[0]["use_cons"], cfgs[0]["adaptive"], cfgs[1]["use_cons"], cfgs[1]["adaptive"]) == \
        (False, True, False, False)
    assert ((cfgs[2]["use_stage"], cfgs[2]["use_progress"], cfgs[0]["use_stage"])
            == (False, True, True))
    # the ablation table alone, seeds 0 and 1, two runs at a time in their own processes, each
    # printing into its own log: seed 0 gives the rows above (the toy's in-process rollouts make a
    # run deterministic), its "full" row from a FlowDPG-only run with the same weights as the main
    # table's FlowDPG
    par_dir = str(tmp_path / "par")
    tables.main(["--table", "ablation", "--seeds", "0", "1", "--jobs", "2", "--run-dir", par_dir]
                + tiny)
    par = json.load(open(tmp_path / "par" / "table_ablation.json"))["results"]
    assert par[0] == abl and set(par[1]) == set(abl) and par[1] != par[0]
    a, b = (torch.load(os.path.join(d, "policy_flowdpg_online.pt"), weights_only=True)["actor"]
            for d in (tmp_path / "all" / "critic_gradient" / "s0",
                      tmp_path / "par" / "FlowDPG_full" / "s0"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert "[tables] seed 1: w_o_both" in open(tmp_path / "par" / "w_o_both" / "s1.log").read()
    with pytest.raises(SystemExit):  # a finished run is refused before any work starts
        tables.main(["--table", "ablation", "--seeds", "0", "--run-dir", par_dir] + tiny)


def test_a_baseline_checkpoint_restores_its_own_modules(tmp_path):
    cfg, _ = train.parse_args(["--env", "toy"])
    base = train.make_agent(cfg, 5, 2, "bc").actor
    ag = train.make_agent(cfg, 5, 2, "dsrl", base=base)
    with torch.no_grad():
        for p in ag.modules["noise_actor"].parameters():
            p.add_(1.0)
    checkpoints.save_ckpt(str(tmp_path / "ck.pt"), ag, "dsrl_offline", 3, {})
    fresh = train.make_agent(cfg, 5, 2, "dsrl", base=base)
    checkpoints.load_ckpt(str(tmp_path / "ck.pt"), fresh)
    for p, q in zip(ag.modules["noise_actor"].parameters(),
                    fresh.modules["noise_actor"].parameters()):
        assert torch.equal(p, q)


@pytest.mark.slow
def test_branch_online_reruns_the_online_phase_alone_from_the_offline_checkpoint(tmp_path):
    """tools.branch_online: with no setting changed, the branch's online phase is the source run's,
    number for number; with --online-execute 0 it trains again from the same offline policy, and
    offline settings are refused before anything is written."""
    from tools import branch_online
    src, same, whole = (str(tmp_path / n) for n in ("src", "same", "whole"))
    results = train.main(TINY + ["--run-dir", src, "--execute", "4"])
    again = branch_online.main([src, same])
    assert list(again) == list(results)
    for row in results:
        assert again[row] == pytest.approx(results[row]), row
    phases = [r["phase"] for r in read_metrics(same)]
    assert phases.count("flowdpg_online") == len([r for r in read_metrics(src)
                                                  if r["phase"] == "flowdpg_online"])
    other = branch_online.main([src, whole, "--set", "online_execute=0"])
    assert (other["FlowDPG (offline)"] == results["FlowDPG (offline)"]
            and other["BC"] == results["BC"])
    assert json.load(open(os.path.join(whole, "config.json")))["online_execute"] == 0
    with pytest.raises(ValueError, match="only the online phase's settings"):
        branch_online.main([src, str(tmp_path / "bad"), "--set", "alpha=0"])
    assert not os.path.exists(tmp_path / "bad")


@pytest.mark.slow
def test_branch_online_takes_the_clip_and_a_refit_critic_as_their_whole_runs(tmp_path):
    """tools.branch_online --set obs_clip=C, C just above D_off's largest |z|: the offline phases
    train on the same inputs, so the branch equals the whole run with --obs-clip C row for row, its
    offline policy evaluated and saved again under the clip; a clip that cuts D_off is refused
    before anything is written.  --refit-critic N with critic settings: the online phase starts
    from a fresh critic of those settings (here four LayerNorm critics) and the offline row stays
    the source's; critic settings without --refit-critic are refused."""
    from tools import branch_online
    src, clip, whole, refit = (str(tmp_path / n) for n in ("src", "clip", "whole", "refit"))
    one = TINY + ["--method", "flowdpg"]
    results = train.main(one + ["--run-dir", src])
    top = branch_online.d_off_max_z(train.parse_args(one)[0])
    assert top > 1.0
    with pytest.raises(ValueError, match="clips D_off"):
        branch_online.main([src, str(tmp_path / "cut"), "--set", f"obs_clip={0.9 * top}"])
    assert not os.path.exists(tmp_path / "cut")
    c = f"{top * 1.0001:.6f}"
    branched = branch_online.main([src, clip, "--set", f"obs_clip={c}"])
    assert branched == train.main(one + ["--run-dir", whole, "--obs-clip", c])
    saved = torch.load(os.path.join(clip, "policy_flowdpg_offline.pt"), weights_only=True)
    assert saved["config"]["obs_clip"] == float(c) and saved["normalizer"]["clip"] == float(c)
    with pytest.raises(ValueError, match="--refit-critic N the critic's"):
        branch_online.main([src, str(tmp_path / "bad"), "--set", "critic_ensemble=4"])
    fresh = branch_online.main([src, refit, "--refit-critic", "5", "--set", "critic_ensemble=4",
                                "--set", "critic_layer_norm=true"])
    assert fresh["FlowDPG (offline)"] == results["FlowDPG (offline)"]
    head = torch.load(os.path.join(refit, "ckpt_flowdpg_online.pt"), weights_only=True)["head"]
    want = train.make_agent(train.parse_args(one + ["--critic-ensemble", "4",
                                                    "--critic-layer-norm"])[0], 5, 2, "flowdpg")
    assert {k: v.shape for k, v in head.items()} == {
        k: v.shape for k, v in want.critic.state_dict().items()}
    assert json.load(open(os.path.join(refit, "config.json")))["critic_ensemble"] == 4


def test_std_floor_reaches_the_saved_normaliser_and_a_branch_refuses_it(tmp_path):
    """--std-floor F: every saved std is at least F (the toy's observations move by less than a
    floor of 10, so every std is the floor); it changes D_off's inputs, so tools.branch_online
    refuses it before anything is written."""
    from tools import branch_online
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "bc", "--n-on", "0", "--std-floor", "10", "--run-dir", run])
    saved = torch.load(os.path.join(run, "policy_bc_offline.pt"), weights_only=True)
    assert saved["config"]["std_floor"] == 10.0
    np.testing.assert_allclose(np.asarray(saved["normalizer"]["obs_std"]), 10.0)
    default = str(tmp_path / "default")
    train.main(TINY + ["--method", "bc", "--n-on", "0", "--run-dir", default])
    std = np.asarray(torch.load(os.path.join(default, "policy_bc_offline.pt"),
                                weights_only=True)["normalizer"]["obs_std"])
    assert std.min() >= data.STD_FLOOR and std.max() < 10.0
    with pytest.raises(ValueError, match="only the online phase's settings"):
        branch_online.main([run, str(tmp_path / "b"), "--set", "std_floor=1"])
    assert not os.path.exists(tmp_path / "b")


def test_extend_offline_equals_the_longer_run_from_the_start(tmp_path):
    """tools.extend_offline: a run trained to N_off 20 and extended to 30 has the offline policies,
    weights and evaluations of a run trained to 30 from the start; a smaller N_off is refused before
    anything is written."""
    from tools import extend_offline
    short, longer, direct = (str(tmp_path / n) for n in ("short", "longer", "direct"))
    offline_only = TINY + ["--n-on", "0"]
    train.main(offline_only + ["--run-dir", short, "--method", "bc,flowdpg"])
    extended = extend_offline.main([short, longer, "--n-off", "30"])
    reference = train.main(offline_only + ["--run-dir", direct, "--method", "bc,flowdpg",
                                           "--n-off", "30"])
    assert list(extended) == list(reference) == ["BC", "FlowDPG (offline)"]
    for row in reference:
        assert extended[row] == pytest.approx(reference[row]), row
    for name in ("ckpt_bc_offline.pt", "ckpt_flowdpg_offline.pt"):
        a, b = (torch.load(os.path.join(d, name), weights_only=True) for d in (longer, direct))
        assert a["step"] == b["step"] == 30 and a["done"] and b["done"]
        for key in a["actor"]:
            assert torch.equal(a["actor"][key], b["actor"][key]), (name, key)
    steps = [r["step"] for r in read_metrics(longer) if r["phase"] == "flowdpg_offline"]
    assert steps == [r["step"] for r in read_metrics(direct) if r["phase"] == "flowdpg_offline"]
    with pytest.raises(ValueError, match="must be larger"):
        extend_offline.main([short, str(tmp_path / "bad"), "--n-off", "20"])
    assert not os.path.exists(tmp_path / "bad")


def test_resume_takes_the_saved_config_and_refuses_what_it_cannot_change(tmp_path, capsys):
    """--resume reads the run folder's config.json: no flag needs typing again; a flag that changes
    what the finished phases read is refused naming it; the evaluation and the online budget may
    change; a folder with no run is an error (exit 2, one line)."""
    run = str(tmp_path / "run")
    saved, _ = train.parse_args(["--env", "airpods", "--n-off", "30", "--run-dir", run])
    os.makedirs(run)
    json.dump(dataclasses.asdict(saved), open(os.path.join(run, "config.json"), "w"))
    cfg, _ = train.parse_args(["--resume", "--run-dir", run])
    assert cfg == dataclasses.replace(saved, resume=True)
    cfg, _ = train.parse_args(["--resume", "--run-dir", run, "--eval-episodes", "7", "--n-on", "5"])
    assert (cfg.eval_episodes, cfg.n_on, cfg.n_off, cfg.env) == (7, 5, 30, "airpods")
    for argv, msg in ((["--n-off", "40"], "--n-off 40 differs from the run's 30"),
                      (["--alpha", "0.3"], "--alpha 0.3 differs from the run's 0.01"),
                      ([], "holds no run to continue")):
        folder = run if argv else str(tmp_path / "none")
        with pytest.raises(SystemExit) as e:
            train.parse_args(["--resume", "--run-dir", folder, *argv])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and msg in err, err


def test_print_config_shows_the_preset_s_settings_and_writes_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert train.main(["--env", "airpods", "--n-on", "7", "--print-config"]) is None
    lines = capsys.readouterr().out.splitlines()
    assert {"--horizon 10", "--n-off 36000", "--n-on 7", "--task easy", "--online-episodes 200",
            "--online-bc-rows d_off", "--dit-dim 64"} <= set(lines), lines
    assert len(lines) == len(dataclasses.fields(train.Config)) and not os.listdir(tmp_path)


@pytest.mark.slow
def test_the_readme_example_acts_with_a_saved_policy_in_its_own_loop(tmp_path):
    """The README's "Use it on your task" code, run as it stands in a fresh python, on a policy a
    tiny run saved."""
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "bc", "--run-dir", run])
    readme = open(os.path.join(ROOT, "README.md")).read()
    code = readme.split("<!-- example:own-loop -->")[1].split("```python\n")[1].split("```")[0]
    assert "runs/toy-all-s0/policy_flowdpg_online.pt" in code and "gym.make(" in code
    code = code.replace("runs/toy-all-s0/policy_flowdpg_online.pt",
                        os.path.join(run, "policy_bc_offline.pt"))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    last = out.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"(success|failure) after \d+ steps, stage \d", last), last


def test_progress_bar_shows_on_a_terminal_and_stays_quiet_elsewhere(monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self):
            return True
    for out, shown in ((Terminal(), True), (io.StringIO(), False)):
        monkeypatch.setattr(sys, "stdout", out)
        bar = reports.progress_bar(10, "[phase]")
        assert bar.disable is not shown
        bar.update(4)
        bar.close()
        text = out.getvalue()
        assert ("[phase]" in text and "4/10" in text and "<" in text) is shown, text  # "<": the ETA


@pytest.mark.slow
def test_a_phase_logs_plain_progress_lines_when_stdout_is_not_a_terminal(tmp_path, capsys):
    train.main(TINY + ["--method", "bc", "--n-off", "40", "--run-dir", str(tmp_path / "run")])
    out = capsys.readouterr().out
    lines = [l for l in out.splitlines() if l.startswith("[bc_offline] step")]
    assert ("\r" not in out and lines[-1].startswith("[bc_offline] step 40/40, ")
            and "s left: actor" in lines[-1])
    assert 2 <= len(lines) <= 21, lines


@pytest.mark.slow
def test_the_learning_curve_measures_without_changing_the_run(tmp_path):
    """--eval-every: the policy is evaluated on the curve's own episodes at the online phase's
    start, each time D_on has that many more episodes, and at its end; the run's results and weights
    are those of the run without it, and curve.json holds the points."""
    base = TINY + ["--method", "flowdpg"]
    plain, curved = str(tmp_path / "plain"), str(tmp_path / "curved")
    first = train.main(base + ["--run-dir", plain])
    again = train.main(base + ["--run-dir", curved, "--eval-every", "2", "--curve-episodes", "3"])
    assert again == first
    a, b = (torch.load(os.path.join(r, "policy_flowdpg_online.pt"), weights_only=True)["actor"]
            for r in (plain, curved))
    assert all(torch.equal(a[k], b[k]) for k in a)
    curve = json.load(open(os.path.join(curved, "curve.json")))["flowdpg_online"]
    # D_on holds 4 episodes at the phase's last point too: the later of the two is kept
    assert [p[0] for p in curve] == [0, 2, 4] and all(0 <= p[1] <= 1 for p in curve)
    rows = [r for r in read_metrics(curved) if "curve/success" in r]
    assert [r["curve/episodes"] for r in rows] == [0, 2, 4, 4]
    assert curve[-1][1] == rows[-1]["curve/success"] and rows[-1]["step"] == 10
    assert not os.path.exists(os.path.join(plain, "curve.json"))


def last_online_line(run):
    return [r for r in read_metrics(run)
            if r["phase"] == "flowdpg_online" and "online/episodes" in r][-1]


@pytest.mark.slow
def test_an_episode_budget_fixes_the_updates_per_chunk_and_resumes_exactly(tmp_path):
    """--online-episodes N: the online phase ends with N episodes in D_on and int(U x executed
    chunks) updates, U = --updates-per-chunk; killed mid-phase and resumed, it ends as the
    uninterrupted run."""
    argv = TINY + ["--method", "flowdpg", "--online-episodes", "20", "--updates-per-chunk", "1",
                   "--ckpt-every", "20"]
    cmd, env, ref, run = reference_run(tmp_path, argv)
    last = last_online_line(ref)
    assert last["online/episodes"] == 20 and last["step"] == int(last["online/chunks"]) > 20
    assert last["online/updates_per_chunk"] == 1.0
    ck = os.path.join(run, "ckpt_flowdpg_online.pt")
    proc = subprocess.Popen(cmd(run), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env)
    _kill_at(proc, lambda: 0 < torch.load(ck, weights_only=True)["step"] < last["step"] - 20,
             "mid-online")
    out = subprocess.run(cmd(run, "--resume"), cwd=ROOT, capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0 and "[flowdpg_online] resumed at step" in out.stdout, out.stderr
    assert (json.load(open(os.path.join(run, "results.json")))
            == json.load(open(os.path.join(ref, "results.json"))))
    got, counts = last_online_line(run), [k for k in last if k.startswith("online/")]
    assert [got[k] for k in counts] == [last[k] for k in counts] and got["step"] == last["step"]


@pytest.mark.slow
def test_a_full_episode_budget_is_evaluated_once_at_the_phase_s_end(tmp_path):
    """Under --online-episodes the learning curve's point for the full D_on is the phase's last
    policy: it is not also evaluated when D_on fills, before the updates that D_on is owed."""
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "flowdpg", "--run-dir", run, "--online-episodes", "4",
                       "--updates-per-chunk", "1", "--eval-every", "2", "--curve-episodes", "2"])
    rows = [r for r in read_metrics(run) if "curve/success" in r]
    last = last_online_line(run)
    assert [r["curve/episodes"] for r in rows] == [0, 2, 4]
    assert rows[-1]["step"] == last["step"] == int(last["online/chunks"])


@pytest.mark.slow
def test_an_episode_budget_holds_with_the_asynchronous_worker(tmp_path):
    run = str(tmp_path / "run")
    train.main(TINY + ["--method", "flowdpg", "--async-rollouts", "--online-episodes", "6",
                       "--updates-per-chunk", "0.5", "--run-dir", run])
    last = last_online_line(run)
    assert last["online/episodes"] == 6 and last["step"] == int(0.5 * last["online/chunks"])


def test_an_episode_budget_refuses_a_cosine_schedule(capsys):
    with pytest.raises(SystemExit) as e:
        train.parse_args(["--online-episodes", "10", "--lr-schedule", "cosine"])
    assert (e.value.code == 2
            and "--online-episodes needs --lr-schedule constant" in capsys.readouterr().err)

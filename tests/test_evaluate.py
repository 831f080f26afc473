"""The evaluation protocol against policies whose scores are known (rollouts.evaluate on the toy),
the receding-horizon truncation of make_policy, evaluate.py policy --x0-zero, and the mean +- std
tables of tables.py over seeds (known per-seed results, no training)."""
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import checkpoints
import evaluate
import tables
import toy_env
import train
from data import Normalizer, env_spec
from dit import sample_actions
from rollouts import evaluate as run_eval
from rollouts import make_policy

SPEC = env_spec(SimpleNamespace(env="toy", task="standard", obs="state"))
PERFECT = toy_env.DemoConfig(speed_low=1.0, noise_std=0.0)


class PlacedToy(toy_env.ToyEnv):
    """The toy with its start and key set (from an episode's first observation) instead of drawn."""

    def __init__(self, start, key):
        super().__init__()
        self.place = np.asarray(start, float), np.asarray(key, float)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        start, self.key_home = self.place
        self._build(start, self.key_home)
        return self._obs(), self._info()


def demonstrator(until_stage=None):
    """The scripted demonstrator, noise-free, as a policy obs -> chunk: called on an episode's first
    observation, it plays the demonstration from that start and key and returns all its actions as
    one chunk (executed open loop).  until_stage k: only the actions up to the step that reaches
    stage k, then zeros (the agent stands still)."""
    def act(obs):
        chunks = []
        for o in obs:
            assert o[4] == 0, "one chunk per episode"
            demo = toy_env.run_demo(PlacedToy(o[0:2], o[2:4]), 0, PERFECT)
            a = np.zeros((toy_env.MAX_STEPS, 2), np.float32)
            n = (len(demo["actions"]) if until_stage is None
                 else int(np.argmax(demo["stage"] >= until_stage)))
            a[:n] = demo["actions"][:n]
            chunks.append(a)
        return np.stack(chunks)
    return act


def test_known_policies_score_what_they_do():
    """The noise-free demonstrator reaches every stage and succeeds in every episode
    (Overall 100 %); the same demonstrator stopped at the key reaches the key stage alone; a policy
    that stands still reaches nothing (0 %, and the time-out's return -1)."""
    res, eps = run_eval(SPEC, demonstrator(), 6, seed=0)
    assert {k: res[k] for k in ("stage/key", "stage/gate", "stage/goal", "success", "avg")} == \
        {"stage/key": 1.0, "stage/gate": 1.0, "stage/goal": 1.0, "success": 1.0, "avg": 1.0}
    assert len(eps) == 6 and all(e["success"] and len(e["actions"]) < toy_env.MAX_STEPS
                                 for e in eps)
    assert (res["return"] == pytest.approx(np.mean([e["return"] for e in eps]))
            and 8.0 < res["return"] <= 9.0)
    key, _ = run_eval(SPEC, demonstrator(until_stage=1), 6, seed=0)
    assert {k: key[k] for k in ("stage/key", "stage/gate", "stage/goal", "success")} == \
        {"stage/key": 1.0, "stage/gate": 0.0, "stage/goal": 0.0, "success": 0.0}
    assert key["avg"] == pytest.approx(1 / 3)
    still = lambda obs: np.zeros((len(obs), 8, 2), np.float32)
    zero, eps = run_eval(SPEC, still, 6, seed=0)
    assert {k: zero[k] for k in ("stage/key", "stage/gate", "stage/goal", "success", "avg")} == \
        {"stage/key": 0.0, "stage/gate": 0.0, "stage/goal": 0.0, "success": 0.0, "avg": 0.0}
    assert (zero["return"] == pytest.approx(-1.0)
            and all(len(e["actions"]) == toy_env.MAX_STEPS for e in eps))


@pytest.mark.parametrize("execute, n_calls", [(3, 27), (0, 10)])
def test_make_policy_returns_the_first_execute_actions_of_each_chunk(execute, n_calls):
    """make_policy returns only the first `execute` actions of each chunk (0: all H = 8), raw, so
    the rollout re-plans every `execute` steps: 27 calls for the toy's 80 steps at execute 3, 10 at
    the whole chunk."""
    norm = Normalizer(obs_mean=np.zeros(5), obs_std=np.ones(5), act_low=-2 * np.ones(2),
                      act_high=2 * np.ones(2))
    cfg = SimpleNamespace(ode_steps=2, horizon=8, device="cpu", x0_zero=False, explore_x0=True,
                          execute=execute)
    chunk = torch.linspace(-0.5, 0.5, 16).view(1, 8, 2)  # normalised: step k is (k - 3.75) / 7.5
    calls = []

    def sampler(s, x0):
        calls.append(len(s))
        return chunk.expand(len(s), 8, 2) * 0  # stand still (raw 0 is normalised 0)
    policy = make_policy(SimpleNamespace(cfg=SimpleNamespace(action_dim=2)), norm, cfg,
                         torch.Generator(), sampler)
    obs = np.zeros((3, 5), np.float32)
    assert policy(obs).shape == (3, execute or 8, 2)
    known = make_policy(SimpleNamespace(cfg=SimpleNamespace(action_dim=2)), norm, cfg,
                        torch.Generator(), lambda s, x0: chunk.expand(len(s), 8, 2))(obs)
    np.testing.assert_allclose(known, np.broadcast_to(2 * chunk.numpy()[:, :execute or 8],
                                                      known.shape), rtol=1e-6)
    calls.clear()
    res, eps = run_eval(SPEC, policy, 2, seed=0)
    assert calls == [2] * n_calls and all(len(e["actions"]) == toy_env.MAX_STEPS for e in eps)


def test_evaluate_policy_x0_zero_is_the_ode_solve_from_zero(tmp_path):
    """evaluate.py policy RUN/policy_X.pt --x0-zero: the results are those of the saved actor's ODE
    solve from x0 = 0 (built here without the flag), written as eval_X_x0zero.*; without the flag,
    x0 is drawn (other results)."""
    cfg, _ = train.parse_args(["--env", "toy", "--eval-episodes", "4"])
    demos = toy_env.generate_demos(6, seed=0)
    norm = Normalizer.fit(demos)
    torch.manual_seed(0)
    agent = train.make_agent(cfg, 5, 2, "flowdpg")
    with torch.no_grad():  # a policy that is not the zero field
        for p in agent.actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = str(tmp_path / "policy_flowdpg_offline.pt")
    checkpoints.save_policy(path, agent, norm, cfg, {"success": 0.0})
    got = evaluate.main(["policy", path, "--x0-zero"])
    assert list(got) == ["flowdpg_offline_x0zero"]
    assert os.path.exists(tmp_path / "eval_flowdpg_offline_x0zero.md")
    assert json.load(open(tmp_path / "eval_flowdpg_offline_x0zero.json")) == got
    actor = agent.actor.eval()
    direct = SimpleNamespace(**{**vars(cfg), "x0_zero": False})
    from_zero = lambda s, x0: sample_actions(actor, s, cfg.ode_steps, x0=torch.zeros_like(x0))
    want, _ = run_eval(SPEC, make_policy(actor, norm, direct, torch.Generator().manual_seed(0),
                                         from_zero), 4, 0)
    assert got["flowdpg_offline_x0zero"] == pytest.approx(want)
    drawn = evaluate.main(["policy", path])["flowdpg_offline"]
    assert drawn["return"] != pytest.approx(want["return"])
    assert os.path.exists(tmp_path / "eval_flowdpg_offline.md")


def _res(x, ret=0.0, key=None):
    """A toy result: every stage x (the key stage key where given), Overall x, Avg x, return ret."""
    return {"stage/key": x if key is None else key, "stage/gate": x, "stage/goal": x, "success": x,
            "avg": x, "return": ret}


def test_tables_print_mean_and_sample_std_over_seeds_and_the_paired_differences(tmp_path,
                                                                                monkeypatch):
    """tables.py --table main over seeds 0 and 1, each run's results known (one_run replaced: no
    training): every cell is the mean +- sample std (ddof 1) of the seeds, the rows in Table
    main_airpods' order with its family headings, and the paired table's differences are each row's
    Overall minus BC's, seed by seed."""
    per_run = {  # (seed, folder) -> the run's {row: results}
        (0, "critic_gradient"): {"QAM (offline)": _res(0.0), "QAM (+online)": _res(0.1),
                                 "FlowDPG (offline)": _res(0.5),
                                 "FlowDPG (+online)": _res(0.6, 2.5, key=0.9)},
        (1, "critic_gradient"): {"QAM (offline)": _res(0.0), "QAM (+online)": _res(0.3),
                                 "FlowDPG (offline)": _res(0.4),
                                 "FlowDPG (+online)": _res(0.5, 1.5, key=0.7)},
        (0, "auxiliary_module"): {"BC": _res(0.2, -1.0),
                                  **{f"{m} (+online)": _res(0.2) for m in ("DSRL", "PLD", "RLT")}},
        (1, "auxiliary_module"): {"BC": _res(0.4, 1.0),
                                  **{f"{m} (+online)": _res(0.4) for m in ("DSRL", "PLD", "RLT")}},
        (0, "value_conditioning"): {f"{m} (+online)": _res(0.3) for m in ("RA-BC", "AWR", "RECAP")},
        (1, "value_conditioning"): {f"{m} (+online)": _res(0.3) for m in ("RA-BC", "AWR", "RECAP")},
    }
    asked = []

    def one_run(rest, flags, methods, seed, base, folder, log=None):
        asked.append((seed, folder, methods))
        return per_run[(seed, folder)]
    monkeypatch.setattr(tables, "one_run", one_run)
    base = str(tmp_path / "t")
    text = tables.main(["--table", "main", "--seeds", "0", "1", "--run-dir", base,
                        "--eval-episodes", "7"])
    assert sorted(asked) == sorted((s, f, m) for s in (0, 1) for f, m in (
        ("critic_gradient", "qam,flowdpg"), ("auxiliary_module", "bc,dsrl,pld,rlt"),
        ("value_conditioning", "rabc,awr,recap")))
    lines = text.splitlines()
    assert lines[0] == (
        "Table main_airpods, toy: mean ± sample std over seeds [0, 1], 7 evaluation episodes each")
    rows = [l for l in lines if l.startswith("| ")]
    assert rows[0] == "| method | key | gate | goal | Overall | Avg | return |"
    assert rows[1] == (
        "| BC (base) | 30 ± 14% | 30 ± 14% | 30 ± 14% | 30 ± 14% | 30 ± 14% | 0.00 ± 1.41 |")
    assert [r.split(" | ")[0][2:] for r in rows[1:14]] == [
        "BC (base)", "*Value-conditioning*", "RA-BC", "AWR", "RECAP",
        "*Auxiliary-module adaptation*", "DSRL", "PLD", "RLT", "*Critic-gradient*", "QAM",
        "FlowDPG (offline)", "FlowDPG (+online)"]
    # the +online row
    assert "| QAM | 20 ± 14% | 20 ± 14% | 20 ± 14% | 20 ± 14% | 20 ± 14% | 0.00 ± 0.00 |" in rows
    assert "| RA-BC | 30 ± 0% | 30 ± 0% | 30 ± 0% | 30 ± 0% | 30 ± 0% | 0.00 ± 0.00 |" in rows
    assert ("| FlowDPG (+online) | 80 ± 14% | 55 ± 7% | 55 ± 7% | 55 ± 7% | 55 ± 7% | 2.00 ± 0.71 |"
            in rows)
    # the paired table: Overall per seed, its mean +- std, the difference from BC per seed and its
    # mean +- std
    assert "| BC (base) | 20 / 40 | 30.0 ± 14.1 |  |  |" in rows
    assert "| FlowDPG (+online) | 60 / 50 | 55.0 ± 7.1 | +40 / +10 | +25.0 ± 21.2 |" in rows
    assert "| FlowDPG (offline) | 50 / 40 | 45.0 ± 7.1 | +30 / +0 | +15.0 ± 21.2 |" in rows
    assert "| QAM | 10 / 30 | 20.0 ± 14.1 | -10 / -10 | -10.0 ± 0.0 |" in rows
    assert "| DSRL | 20 / 40 | 30.0 ± 14.1 | +0 / +0 | +0.0 ± 0.0 |" in rows
    assert open(os.path.join(base, "table_main.md")).read() == text + "\n"
    saved = json.load(open(os.path.join(base, "table_main.json")))
    assert (saved["seeds"] == [0, 1] and saved["results"][1]["FlowDPG (+online)"]
            == per_run[(1, "critic_gradient")]["FlowDPG (+online)"])


@pytest.mark.parametrize("argv,msg",
                         [(["policy", "no/such/policy_x.pt"], "no/such/policy_x.pt not found"),
                          (["disturbances", "no/such/run"], "no/such/run is not a run folder"),
                          (["policy", "p.pt", "--episodes", "0"], "--episodes must be positive"),
                          (["replay"], "invalid choice: 'replay'")])
def test_bad_evaluate_input_gets_one_line_message(argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and msg in err, err


@pytest.mark.parametrize("argv,msg", [(["summarize", "no/such/folder"], "no/such/folder"),
                                      (["policy", "CORRUPT"], "is not a saved policy")])
def test_missing_folder_and_corrupt_policy_exit_2_in_one_line(argv, msg, tmp_path, capsys):
    """Bad input found after parsing (a folder that is not there, a file that is not a policy) is
    one line on stderr and exit code 2, as the parser's own errors (train.run_cli)."""
    corrupt = tmp_path / "policy_bc_offline.pt"
    corrupt.write_bytes(b"not a torch file")
    argv = [str(corrupt) if a == "CORRUPT" else a for a in argv]
    with pytest.raises(SystemExit) as e:
        train.run_cli(lambda: evaluate.main(argv))
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ") and msg in err, err


def test_paired_interval_is_the_percentile_bootstrap_of_the_mean():
    """reports.paired_interval against a bootstrap written out with numpy: resample the seeds'
    differences with replacement, take the mean, read the 2.5 and 97.5 percentiles."""
    from reports import paired_interval, paired_interval_table
    d = np.array([18.0, 46.0, 20.0, 34.0, 28.0])
    rng = np.random.default_rng(1)
    means = d[rng.integers(0, len(d), (200_000, len(d)))].mean(1)
    lo, hi = paired_interval(d)
    np.testing.assert_allclose([lo, hi], np.percentile(means, [2.5, 97.5]), atol=0.6)
    assert d.min() < lo < d.mean() < hi < d.max()
    res = [{"BC": {"success": b / 100}, "FlowDPG": {"success": (b + x) / 100}}
           for b, x in zip([50] * 5, d)]
    assert (f"| FlowDPG | +29.2 | [{lo:+.1f}, {hi:+.1f}] |"
            in paired_interval_table(res, [0, 1, 2, 3, 4]))

"""The project's promises about itself: the README's result tables are its committed files, no file
names a work period or an issue number, the toy runs without MuJoCo, and the import graph runs one
way."""
import ast
import glob
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from tools import results  # noqa: E402


def tracked(*patterns):
    out = subprocess.run(["git", "ls-files", "--", *patterns], cwd=ROOT,
                         capture_output=True, text=True)
    files = out.stdout.split()
    assert out.returncode == 0 and files, out.stderr
    return files


def test_readme_tables_are_the_committed_results():
    """Each README block between <!-- results:NAME --> markers is results/NAME.json rendered, so a
    number typed by hand fails; and the README quotes a table for each environment."""
    blocks = results.readme_blocks(open(os.path.join(ROOT, "README.md")).read())
    assert {"toy_main", "airpods_online", "reproduces"} <= set(blocks), sorted(blocks)
    for name, body in blocks.items():
        assert body == results.render_block(name), (
            f"README block {name} differs from results/{name}.json")
    docs = open(os.path.join(ROOT, "docs", "results.md")).read()
    for path in glob.glob(os.path.join(ROOT, "results", "*.json")):
        res = results.load(os.path.basename(path)[:-len(".json")])
        assert results.render(res) in docs, (
            f"docs/results.md is stale for {path} (python -m tools.results)")
        assert res["command"].startswith(("python ", "OMP_NUM_THREADS"))
        assert re.fullmatch(r"[0-9a-f]{40}", res["commit"]), res["commit"]


def test_tables_are_printed_from_their_numbers():
    """A table's text is what the pipeline prints from its numbers: a seed summary's Overall column
    and paired table follow from its per-seed results (reports.summarize_seeds), a single run's rows
    from its results."""
    import numpy as np

    from reports import paired_table
    checked = 0
    for path in glob.glob(os.path.join(ROOT, "results", "*.json")):
        res = results.load(os.path.basename(path)[:-len(".json")])
        if res["data"] is None:  # a printout (a benchmark), not a table
            continue
        # one run: results.json {row: results}, disturbance.json {family: ...}
        if "seeds" not in res["data"]:
            for name, r in res["data"].items():
                if "success" in r:
                    row = f"| {name} |"
                    assert (row in res["text"]
                            and f"| {100 * r['success']:.0f}% |" in res["text"]), (path, name)
                else:
                    for cell in r.values():
                        assert (f"({cell['n_recovered']}/{cell['n_fired']})" in res["text"]
                                or not cell["n_fired"]), path
            checked += 1
            continue
        per_seed, seeds = res["data"]["results"], res["data"]["seeds"]
        if len(per_seed) > 1:
            assert paired_table(per_seed, seeds) in res["text"], path
        for name in per_seed[0]:
            x = 100 * np.array([r[name]["success"] for r in per_seed])
            sd = x.std(ddof=1) if len(x) > 1 else 0.0
            assert (f"| {name} |" in res["text"]
                    and f"{x.mean():.0f} ± {sd:.0f}%" in res["text"]), (path, name)
        checked += 1
    assert checked >= 2


HISTORY = re.compile(r"\bsessions? [0-9]|\bissues? #?[0-9]|\bissue #[0-9]|"
                     + "AIRPODS" + "_NOTES", re.I)
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")


def test_no_file_names_a_work_period_or_an_issue():
    hits = [f"{path}:{i}: {line.strip()}" for path in tracked("README.md", "docs/*.md", "*.py")
            for i, line in enumerate(open(os.path.join(ROOT, path)), 1) if HISTORY.search(line)]
    assert not hits, "\n".join(hits[:10])
    # commit hashes only in the generated provenance lines
    prose = results.BLOCK.sub("", open(os.path.join(ROOT, "README.md")).read())
    prose = re.sub(r"(?m)^Printed by `.*$", "",
                   open(os.path.join(ROOT, "docs", "results.md")).read()) + prose
    for path in tracked("docs/*.md"):
        if not path.endswith("results.md"):
            prose += open(os.path.join(ROOT, path)).read()
    assert not HASH.findall(prose), HASH.findall(prose)[:5]


@pytest.mark.slow
def test_the_toy_runs_without_mujoco(tmp_path):
    """python train.py --env toy with MuJoCo unimportable: a tiny run trains and evaluates, and
    never imports it."""
    code = ("import sys; sys.modules['mujoco'] = None; sys.argv = ['train.py']; import train; "
            "res = train.main(['--env', 'toy', '--n-off', '6', '--n-on', '4', '--n-sync', '2', "
            "'--n-warmup', '2', '--n-demos', '6', '--eval-episodes', '2', '--sarm-steps', '5', "
            "'--log-every', '2', '--rollout-every', '2', '--rollout-episodes', '1', "
            "'--batch-size', '8', '--no-plots', '--run-dir', sys.argv[0] + '_run']); "
            "assert list(res) == ['BC', 'FlowDPG (offline)', 'FlowDPG (+online)'], res; "
            "assert 'mujoco' not in {m for m in sys.modules if sys.modules[m] is not None}; "
            "print('ok')")
    code = code.replace("sys.argv[0] + '_run'", repr(str(tmp_path / "run")))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
    blocked = subprocess.run([sys.executable, "-c",
                              "import sys; sys.modules['mujoco'] = None; import airpods_env"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert blocked.returncode != 0 and "mujoco" in blocked.stderr        # the block itself works


def imports_of(path, local):
    """The local modules a file imports at its top level (not inside functions: those are lazy on
    purpose)."""
    tree = ast.parse(open(path).read())
    names = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names & local


def test_import_graph_runs_one_way():
    """The pipeline's top-level imports form no cycle, nothing in the pipeline imports tools/, and
    the tools import pipeline modules only, never each other."""
    top = {os.path.basename(p)[:-3]: p for p in glob.glob(os.path.join(ROOT, "*.py"))}
    graph = {name: imports_of(path, set(top) | {"tools"}) for name, path in top.items()}
    assert all("tools" not in deps for deps in graph.values()), graph
    state = {}

    def visit(n, stack):
        state[n] = "open"
        for d in graph.get(n, ()):
            assert state.get(d) != "open", f"import cycle: {' -> '.join(stack + [n, d])}"
            if d not in state:
                visit(d, stack + [n])
        state[n] = "done"
    for n in graph:
        if n not in state:
            visit(n, [])
    tools = ({os.path.basename(p)[:-3] for p in glob.glob(os.path.join(ROOT, "tools", "*.py"))}
             - {"__init__"})
    for t in tools:
        text = open(os.path.join(ROOT, "tools", f"{t}.py")).read()
        assert not re.search(r"^\s*(from tools|import tools|from \.)", text, re.M), t
        assert not re.search(r"^\s*(from|import) (" + "|".join(tools) + r")\b", text, re.M), t


@pytest.mark.skipif(not os.path.exists(os.path.join(ROOT, ".git")), reason="not a git checkout")
def test_results_record_the_full_commit_and_refuse_an_unknown_one():
    """tools.results keeps the full 40-digit hash whatever form --commit takes, and refuses a commit
    the repository does not hold, so a recorded table always names a commit a reader can check
    out."""
    head = results.full_commit()
    assert re.fullmatch(r"[0-9a-f]{40}", head)
    assert results.full_commit(head[:7]) == head
    with pytest.raises(SystemExit, match="not a commit"):
        results.full_commit("0" * 12)


def test_a_results_file_may_show_the_readme_some_of_its_tables():
    """results.brief: the tables whose captions start with the named beginnings, caption and all,
    in the text's order; a beginning that names no table is an error, not an empty block."""
    text = ("mean over seeds\n\n| a |\n|---|\n\nOverall per seed\n\n| b |\n|---|\n\n"
            "Paired difference from X\n\n| c |\n|---|")
    assert results.brief(text, ["Paired", "Overall"]) == \
        "Overall per seed\n\n| b |\n|---|\n\nPaired difference from X\n\n| c |\n|---|"
    res = {"title": "T", "text": text, "command": "python x", "commit": "0" * 40, "cpu": "c",
           "date": "d", "readme_sections": ["Overall"]}
    assert "| a |" in results.render(res) and "| a |" not in results.render(res, readme=True)
    with pytest.raises(ValueError, match="1 tables"):
        results.brief(text, ["Overall", "Recovery"])


FOREIGN_FLAGS = {"--help",                               # argparse's own
                 "--standalone", "--nproc_per_node",     # torchrun's
                 "--verify", "--quiet",                  # git rev-parse's (tools/results.py)
                 "--flag", "--no-flag"}                  # config.setting's docstring:
                                                         # the pattern, not a flag


def defined_flags():
    """Every flag the project's command lines define: Config's generated ones (booleans also --no-X)
    and each literal add_argument("--x", ...) in the top-level modules and tools/."""
    from config import Config, flag_of
    out = set()
    for f in Config.__dataclass_fields__.values():
        out.add(flag_of(f))
        if f.type is bool:
            out.add("--no-" + flag_of(f)[2:])
    for path in tracked("*.py"):
        if path.startswith("tests/"):
            continue
        for node in ast.walk(ast.parse(open(os.path.join(ROOT, path)).read())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
                names = [a.value for a in node.args
                         if isinstance(a, ast.Constant) and str(a.value).startswith("--")]
                out.update(names)
                if any(getattr(k.value, "attr", "") == "BooleanOptionalAction"
                       for k in node.keywords):
                    out.update("--no-" + n[2:] for n in names)
    return out


def test_every_flag_named_in_a_message_or_docstring_exists():
    """A string in the code (a message, a docstring, a usage line) that names --some-flag names one
    that a command line of the project defines (train.py, evaluate.py, tables.py, airpods_demos.py,
    tools/)."""
    known, named = defined_flags() | FOREIGN_FLAGS, {}
    for path in tracked("*.py"):
        if path.startswith("tests/"):
            continue
        for node in ast.walk(ast.parse(open(os.path.join(ROOT, path)).read())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                for flag in re.findall(r"(?<![\w-])--[a-z][a-z0-9_-]*[a-z0-9]", node.value):
                    named.setdefault(flag, path)
    assert {"--n-off", "--resume", "--x0-zero"} <= set(named) and "--n-off" in known
    unknown = {f: p for f, p in named.items() if f not in known}
    assert not unknown, f"flags named in the code that no command line defines: {unknown}"


def test_readme_is_short_and_links_the_paper():
    text = open(os.path.join(ROOT, "README.md")).read()
    assert len(text.splitlines()) <= 300
    assert "https://flowdpg.github.io" in text and "@article{" in text
    assert os.path.getsize(os.path.join(ROOT, "docs", "figures", "toy_rollouts.png")) > 10_000


def test_methods_are_read_from_one_table():
    """The pipeline asks the table of methods (methods.METHODS, baselines.BASELINES) what a method
    does, never its name: no `method == "..."` or `method in (...)` test in the modules a run
    goes through; every entry names functions; train.py, Algorithm 1, stays under 500 lines."""
    import baselines
    import config
    import methods
    name_test = re.compile(r"method\s*(==|!=)\s*[\"']|method\s+(not\s+)?in\s+[(\[{]")
    for f in ("train.py", "methods.py", "baselines.py", "online.py", "phase.py", "rollouts.py",
              "checkpoints.py"):
        hits = [line.strip() for line in open(os.path.join(ROOT, f)) if name_test.search(line)]
        assert not hits, (f, hits)
    assert tuple(methods.METHODS) == config.METHODS
    assert all(callable(m["actor"]) and set(m) == {"actor", "critic", "online", "dpg"}
               for m in methods.METHODS.values())
    for name, entry in baselines.BASELINES.items():
        assert all(callable(entry[k]) for k in ("modules", "update", "chunk")), name
        assert entry["family"] in ("value-conditioning", "auxiliary-module", "critic-gradient")
    assert len(open(os.path.join(ROOT, "train.py")).read().splitlines()) < 500

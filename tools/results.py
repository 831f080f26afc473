"""The committed results: one small JSON file per measured table under results/, with the command
that printed it, the commit it ran at, the CPU and the date.  The README's tables and
docs/results.md are printed from these files, never typed: a test checks that each README table
equals its file.

    python -m tools.results record toy_main runs/toy-seeds/summary --command "python train.py ..."
        --wall-s 812
    python -m tools.results  # rewrite docs/results.md and the README's result blocks from results/

A README block is the text between `<!-- results:NAME -->` and `<!-- /results:NAME -->`.
"""
import argparse
import datetime
import glob
import json
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "results")
BLOCK = re.compile(r"(<!-- results:(?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)"
                   r"(<!-- /results:(?P=name) -->)", re.S)


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform
    return platform.processor() or platform.machine()


def full_commit(rev="HEAD"):
    """The full 40-digit hash of a commit of this repository (a short hash or HEAD as given to
    --commit)."""
    out = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], cwd=ROOT,
                         capture_output=True, text=True)
    if not out.stdout.strip():
        raise SystemExit(f"results: {rev!r} is not a commit of this repository")
    return out.stdout.strip()


def load(name):
    path = os.path.join(RESULTS, f"{name}.json")
    if not os.path.exists(path):
        raise SystemExit(f"results: {path} not found (python -m tools.results record {name} ...)")
    with open(path) as f:
        return json.load(f)


def brief(text, sections):
    """The tables of a printed summary whose caption starts with one of sections, each with its
    caption, in their order (a summary is caption, blank line, table, blank line, ...)."""
    parts = text.strip().split("\n\n")
    keep = [f"{cap}\n\n{table}" for cap, table in zip(parts, parts[1:])
            if cap.startswith(tuple(sections)) and table.startswith("|")]
    if len(keep) != len(sections):
        raise ValueError(f"results: {len(keep)} tables in the text start with one of {sections}")
    return "\n\n".join(keep)


def render(res, readme=False):
    """A result as the README and docs/results.md show it: its title, the table as the pipeline
    printed it, and one provenance line.  readme: only the tables whose captions start with one
    of res["readme_sections"], where the file names them (a long seeds summary)."""
    wall = f", {res['wall_s'] / 60:.0f} min wall" if res.get("wall_s") else ""
    text = res["text"].strip()
    if readme and res.get("readme_sections"):
        text = brief(text, res["readme_sections"])
    return (f"**{res['title']}**\n\n{text}\n\n"
            f"Printed by `{res['command']}` at commit {res['commit'][:7]}, {res['cpu']}, "
            f"{res['date']}{wall}." + (f" {res['note']}" if res.get("note") else "") + "\n")


def record(name, stem, command, title, wall_s=None, commit=None, note=None, code=False,
           readme_sections=()):
    """results/<name>.json from a table the pipeline wrote: <stem>.md (its text) and, where there is
    one, <stem>.json (its numbers).  code: the text is a program's printout, shown as a code
    block.  readme_sections: the captions' beginnings of the tables the README shows (brief)."""
    if not os.path.exists(stem + ".md"):
        raise SystemExit(f"results: {stem}.md not found: pass a finished table's path "
                         f"without its ending")
    text = open(stem + ".md").read().strip()
    res = {"title": title, "command": command, "commit": full_commit(commit or "HEAD"),
           "cpu": cpu_model(), "date": datetime.date.today().isoformat(), "wall_s": wall_s,
           "note": note, "text": f"```\n{text}\n```" if code else text,
           "data": json.load(open(stem + ".json")) if os.path.exists(stem + ".json") else None}
    if readme_sections:
        brief(res["text"], readme_sections)     # each names one table of the text
        res["readme_sections"] = list(readme_sections)
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f"{name}.json"), "w") as f:
        json.dump(res, f, indent=1)
        f.write("\n")
    return res


CONTROL = "FlowDPG (+online), D_off only"           # airpods_online's control row: online_ratio 0
ALG1 = "FlowDPG (+online), Algorithm 1's rule"      # its --online-bc-rows all, --explore-sigma 1


def overall(res, row):
    """A row's mean end-to-end success (%) over the seeds a result holds (one seed: that run's)."""
    d = res["data"]
    runs = d["results"] if "results" in d else [d]
    return 100 * sum(r[row]["success"] for r in runs) / len(runs)


def paired(res, row, base):
    """row's mean paired difference in Overall from base over a result's seeds, with its 95 %
    bootstrap interval (reports.paired_interval): "+2.0 [-4, +9]"."""
    from reports import paired_interval
    d = [100 * (r[row]["success"] - r[base]["success"]) for r in res["data"]["results"]]
    lo, hi = paired_interval(d)
    return f"{sum(d) / len(d):+.1f} [{lo:+.0f}, {hi:+.0f}]"


def reproduces():
    """The README's "what reproduces here" table, from the result files: each of the paper's claims
    beside what this code measured and the file it comes from."""
    toy, air, q2, tab = (load(n) for n in ("toy_main", "airpods_online", "airpods_q2",
                                           "toy_table_main"))
    n_toy, fd, on = len(toy["data"]["seeds"]), "FlowDPG (offline)", "FlowDPG (+online)"
    n_air = f"{len(air['data']['seeds'])} seeds"
    bench = load("bench_updates")["text"]
    bptt = dict(re.findall(r"T = (\d+): BPTT-DPG / FlowDPG actor update: time x([0-9.]+)", bench))
    baselines = [r for r in tab["data"]["results"][0]
                 if r not in ("BC (base)", fd, "FlowDPG (+online)")]
    below = [r for r in baselines if overall(tab, r) < overall(tab, fd)]
    delta = [100 * (f["+Online"]["recovery"] - f["Offline"]["recovery"])
             for f in q2["data"].values()]
    rows = [("FlowDPG (offline) above BC (Table 1)", "64 → 88 %",
             f"toy, {n_toy} seeds: {overall(toy, 'BC'):.1f} → {overall(toy, fd):.1f} %; "
             f"AirPods, {n_air}: {overall(air, 'BC'):.1f} → {overall(air, fd):.1f} % "
             f"(paired {paired(air, fd, 'BC')})", "toy_main, airpods_online"),
            ("the online phase adds (Table 1)", "88 → 92 %",
             f"toy: {overall(toy, fd):.1f} → {overall(toy, on):.1f} %; AirPods, {n_air}: "
             f"{overall(air, fd):.1f} → {overall(air, on):.1f} % (paired {paired(air, on, fd)}; "
             f"− the same updates on D_off alone {paired(air, on, CONTROL)}); Algorithm 1's "
             f"rule: {overall(air, ALG1):.1f} % ({paired(air, ALG1, fd)})",
             "toy_main, airpods_online"),
            ("online RL recovers from disturbances (Table 2)", "+6 to +18 points per family",
             "AirPods, seed 0: " + " / ".join(f"{d:+.0f}" for d in delta) + " points",
             "airpods_q2"),
            ("FlowDPG above the seven baselines (Table 1)", "7 of 7",
             f"toy table, {len(tab['data']['seeds'])} seeds: {len(below)} of {len(baselines)} "
             f"below FlowDPG (offline) on the mean", "toy_table_main"),
            ("no backprop through the ODE: an update costs about BC's (Sec. 3.2)",
             "one extra forward pass",
             "BPTT-DPG / FlowDPG update time " + " / ".join(f"×{v}" for v in bptt.values())
             + " at T = " + " / ".join(bptt), "bench_updates")]
    lines = ["| the paper's claim | paper | here | results/ |", "|---|---|---|---|"]
    lines += [f"| {c} | {p} | {h} | {w} |" for c, p, h, w in rows]
    return "\n".join(lines) + "\n"


def render_block(name):
    return reproduces() if name == "reproduces" else render(load(name), readme=True)


def readme_blocks(text):
    """{name: body} of the result blocks in a README's text."""
    return {m["name"]: m["body"] for m in BLOCK.finditer(text)}


def write_all():
    """docs/results.md from every file in results/, and each README block from its file."""
    names = sorted(os.path.basename(p)[:-len(".json")]
                   for p in glob.glob(os.path.join(RESULTS, "*.json")))
    doc = ["# Results", "",
           "Every table here is printed from its file in `results/` by `python -m tools.results`; "
           "the README quotes some of them. Each names the command that printed it, the commit, "
           "the CPU and the date.", ""]
    doc += [render(load(n)) for n in names]
    with open(os.path.join(ROOT, "docs", "results.md"), "w") as f:
        f.write("\n".join(doc))
    readme = os.path.join(ROOT, "README.md")
    text = open(readme).read()
    missing = [n for n in readme_blocks(text)
               if n != "reproduces" and not os.path.exists(os.path.join(RESULTS, f"{n}.json"))]
    for n in missing:
        print(f"results: README block {n} has no results/{n}.json yet; left as it is")
    new = BLOCK.sub(lambda m: m.group(0) if m["name"] in missing
                    else m.group(1) + render_block(m["name"]) + m.group(4), text)
    with open(readme, "w") as f:
        f.write(new)
    print(f"results: docs/results.md ({len(names)} tables) and {len(readme_blocks(new))} "
          f"README blocks written")


def main(argv=None):
    p = argparse.ArgumentParser(
        description="record a measured table under results/, or print them all")
    sub = p.add_subparsers(dest="what")
    rec = sub.add_parser("record",
                         help="results/NAME.json from a finished table (STEM.md and STEM.json)")
    rec.add_argument("name")
    rec.add_argument("stem", help="e.g. runs/toy-seeds/summary or runs/toy-tables/table_main")
    rec.add_argument("--command", required=True, help="the command that printed it, exactly as run")
    rec.add_argument("--title", required=True)
    rec.add_argument("--wall-s", type=float, default=None, help="its wall time")
    rec.add_argument("--commit", default=None, help="the commit it ran at (default: HEAD)")
    rec.add_argument("--note", default=None, help="one sentence on how it ran (load, machine)")
    rec.add_argument("--code", action="store_true",
                     help="the text is a printout: show it as a code block")
    rec.add_argument("--readme-section", action="append", default=[], metavar="CAPTION",
                     help="the README shows only the tables whose captions start so "
                     "(repeatable; default: all of the text)")
    args = p.parse_args(argv)
    if args.what == "record":
        if not re.fullmatch(r"[a-z0-9_]+", args.name):
            p.error(f"NAME must be lowercase letters, digits and _, got {args.name!r}")
        record(args.name, args.stem, args.command, args.title, args.wall_s, args.commit, args.note,
               args.code, args.readme_section)
    write_all()


if __name__ == "__main__":
    sys.exit(main())

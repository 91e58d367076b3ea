"""Renders the generated blocks of the docs from the committed results.

A generated block is a spec line, the lines it renders, and an end line:

    <!-- render {"kind": "accuracy", "csv": "quick-seeds", "task": "night", ...} -->
    | method | arm | ... |
    <!-- /render -->

The spec is JSON; the lines between are what this script writes. Numbers
in the docs' results therefore come from `docs/experiment/<csv>.csv` (the
experiment runner's results.csv, columns table, seed, task, arm, trials,
metric, value) and cannot drift from them: `--check` (run by ctest as
docs_render_test) fails when a block differs from what the CSVs give.

Kinds:
  accuracy   a table of evaluation accuracy (%) by arm and trials: mean and
             sample standard deviation over the seeds when there are more
             than one. Spec: csv, task, arms (in row order; "theta*" is the
             policy before adaptation, its 0-trial cell), columns (from
             "method", "arm", "0", "1", "2", "5", "paper", "ess5", "cos5"),
             labels (arm -> the row's text, optional).
             paper: the paper's Table I (car racing) for its three methods.
             ess5, cos5: the Adapt's effective sample size and
             cos(G^T P, g_test) after the fifth trial (first seed).
  status     the front page's status line: the best weighted arm against
             the best of fine-tuning and DAgger after the last trial, paired
             over seeds, with the 95 % interval of the difference (Student t
             over seeds). Spec: csv, task, trials, scale (words for the run).

usage: /usr/bin/python3 docs/render.py [--check] [FILE.md ...]
  (default files: README.md and docs/*.md)
"""
import argparse
import csv
import glob
import json
import math
import os
import re
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPEC = re.compile(r"^<!-- render (\{.*\}) -->$")
END = "<!-- /render -->"

# The paper's Table I (car racing): accuracy % after 1, 2 and 5 trials.
PAPER_TABLE_I = {
    "dagger": "5.1 / 6.2 / 8.5",
    "finetune": "9.2 / 12.6 / 17.9",
    "weighted-paper": "21.5 / 39.7 / 53.2",
}
METHOD = {"theta*": "theta*", "dagger": "DAgger", "finetune": "Fine-tune"}
# Two-sided 95 % quantiles of Student's t, by degrees of freedom.
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
        10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}


def t975(df):
    known = [d for d in sorted(T975) if d <= df]
    return T975[known[-1]] if known else float("nan")


def load(name):
    rows = []
    with open(os.path.join(ROOT, "docs", "experiment", name + ".csv")) as f:
        for r in csv.DictReader(f):
            r["trials"] = int(r["trials"])
            r["seed"] = int(r["seed"])
            rows.append(r)
    return rows


def values(rows, table, task, arm, trials, metric):
    """{seed: value} of one cell."""
    return {r["seed"]: float(r["value"]) for r in rows
            if r["table"] == table and r["task"] == task and r["arm"] == arm and r["trials"] == trials
            and r["metric"] == metric}


def pct(by_seed):
    if not by_seed:
        return ""
    v = [100 * x for x in by_seed.values()]
    if len(v) == 1:
        return f"{v[0]:.1f}"
    return f"{statistics.mean(v):.1f} ± {statistics.stdev(v):.1f}"


def count(x):
    return f"{x:.1f}" if x < 10 else f"{x:,.0f}"


def method(arm):
    return METHOD.get(arm, "Weighted" if arm.startswith("weighted") else arm)


def accuracy(spec):
    rows = load(spec["csv"])
    task, labels = spec["task"], spec.get("labels", {})
    heads = {"method": "method", "arm": "arm", "0": "0 trials", "1": "1 trial", "2": "2 trials", "5": "5 trials",
             "paper": "paper 1 / 2 / 5", "ess5": "ESS after 5", "cos5": "cos(G^T P, g_test) after 5"}
    columns = spec["columns"]
    out = ["| " + " | ".join(heads[c] for c in columns) + " |", "|" + "---|" * len(columns)]
    for arm in spec["arms"]:
        cells = []
        for c in columns:
            if c == "method":
                cells.append(method(arm))
            elif c == "arm":
                cells.append(labels.get(arm, "(no adaptation)" if arm == "theta*" else arm))
            elif c in ("0", "1", "2", "5"):
                trials = int(c)
                theta = arm == "theta*"
                cells.append(pct(values(rows, "evaluation", task, arm, trials, "accuracy"))
                             if theta == (trials == 0) else "")
            elif c == "paper":
                cells.append(PAPER_TABLE_I.get(arm, ""))
            elif c in ("ess5", "cos5"):
                metric = "effective_sample_size" if c == "ess5" else "gradient_cosine"
                v = values(rows, "adapt", task, arm, 5, metric)
                first = v.get(min(v)) if v else None
                cells.append("" if first is None else count(first) if c == "ess5" else f"{first:.3f}")
        out.append(("| " + " | ".join(cells) + " |").replace("|  |", "| |").replace("|  |", "| |"))
    return out


def paper_gap(trials):
    """The paper's weighted minus fine-tuning after `trials` (Table I)."""
    column = {1: 0, 2: 1, 5: 2}[trials]
    w, f = (float(PAPER_TABLE_I[a].split(" / ")[column]) for a in ("weighted-paper", "finetune"))
    return f"{w - f:+.1f} points"


def status(spec):
    """The best weighted arm against the best baseline, paired over seeds."""
    rows = load(spec["csv"])
    task, trials = spec["task"], spec["trials"]
    arms = sorted({r["arm"] for r in rows if r["table"] == "evaluation" and r["task"] == task})

    def cell(arm):
        return values(rows, "evaluation", task, arm, trials, "accuracy")

    def mean(arm):
        v = cell(arm)
        return statistics.mean(v.values()) if v else -1

    weighted = [a for a in arms if a.startswith("weighted") and cell(a)]
    baselines = [a for a in ("finetune", "dagger") if cell(a)]
    best_w = max(weighted, key=mean)
    best_b = max(baselines, key=mean)
    a, b = cell(best_w), cell(best_b)
    seeds = sorted(set(a) & set(b))
    d = [100 * (a[s] - b[s]) for s in seeds]
    m = statistics.mean(d)
    low = high = m
    if len(d) > 1:
        half = t975(len(d) - 1) * statistics.stdev(d) / math.sqrt(len(d))
        low, high = m - half, m + half
        interval = f"95 % interval [{low:+.1f}, {high:+.1f}]"
    else:
        interval = "one seed, so no interval"
    if len(d) > 1 and low > 0:
        headline, verdict = "Importance weighting beats the baselines here.", "the interval excludes 0"
    elif len(d) > 1 and high < 0:
        headline, verdict = "The baselines beat importance weighting here.", "the interval excludes 0"
    elif len(d) > 1:
        headline, verdict = ("No importance weighting is shown to beat the baselines.",
                             "the interval includes 0, so this run cannot tell them apart")
    else:
        headline, verdict = ("No importance weighting is shown to beat the baselines.",
                             "one seed cannot tell them apart")
    return [f"**Status.** {headline} After {trials} trials on {task} ({spec['scale']}, {len(d)} seed{'' if len(d) == 1 else 's'}, "
            f"paired), the best weighted arm ({best_w}) minus the best baseline ({method(best_b).lower()}) is "
            f"{m:+.1f} accuracy points, {interval}: {verdict}. The paper reports {paper_gap(trials)} "
            f"(its Table I). Details: [docs/experiment.md](docs/experiment.md#results)."]


KINDS = {"accuracy": accuracy, "status": status}


def render(text):
    lines = text.split("\n")
    out, i = [], 0
    while i < len(lines):
        m = SPEC.match(lines[i])
        out.append(lines[i])
        i += 1
        if not m:
            continue
        spec = json.loads(m.group(1))
        out.extend(KINDS[spec["kind"]](spec))
        start = i
        while i < len(lines) and lines[i] != END:
            if SPEC.match(lines[i]):
                sys.exit(f"render: the block at line {start} has no {END} before the next block")
            i += 1
        if i == len(lines):
            sys.exit(f"render: a block has no {END}")
    return "\n".join(out)


def self_test():
    """A block whose text differs from its CSV is found, and rendering it
    gives the committed text back."""
    with open(os.path.join(ROOT, "docs", "experiment.md")) as f:
        text = f.read()
    rendered = render(text)
    lines = rendered.split("\n")
    cell = next(i for i, line in enumerate(lines) if SPEC.match(line)) + 3  # first row after the head
    tampered = lines[:cell] + [re.sub(r"\d", lambda m: str((int(m.group()) + 1) % 10), lines[cell], count=1)] \
        + lines[cell + 1:]
    assert tampered[cell] != lines[cell], lines[cell]
    assert render("\n".join(tampered)) == rendered, "rendering a tampered block does not restore it"
    assert "\n".join(tampered) != rendered
    print(f"render: self-test: a changed cell ({tampered[cell]!r}) is found and restored")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="fail if a block differs from the CSVs")
    parser.add_argument("--self_test", action="store_true",
                        help="check that a changed number in a generated block is found")
    parser.add_argument("files", nargs="*")
    args = parser.parse_args()
    if args.self_test:
        return self_test()
    files = args.files or [os.path.join(ROOT, "README.md")] + sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
    stale, blocks = [], 0
    for path in files:
        with open(path) as f:
            text = f.read()
        blocks += sum(1 for line in text.split("\n") if SPEC.match(line))
        new = render(text)
        if new != text:
            stale.append(os.path.relpath(path, ROOT))
            if not args.check:
                with open(path, "w") as f:
                    f.write(new)
    if args.check and stale:
        sys.exit(f"render: {', '.join(stale)} differ from docs/experiment/*.csv: run /usr/bin/python3 docs/render.py")
    print(f"render: {blocks} blocks {'checked' if args.check else 'rendered'}"
          + (f", {len(stale)} files {'stale' if args.check else 'rewritten'}" if stale else ""))


if __name__ == "__main__":
    main()

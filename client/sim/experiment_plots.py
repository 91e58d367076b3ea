"""The experiment runner's plots, drawn from the CSVs of one run.

    /usr/bin/python3 experiment_plots.py RESULTS_DIR

Reads results.csv, episodes.csv, overrides.csv, adapt_progress.csv,
weights.csv and positions.csv (experiment.h describes them) and writes, into
RESULTS_DIR:
  accuracy_vs_trials.png       accuracy on held-out seeds against trials, per
                               test task, mean and std over seeds per arm
  cumulative_overrides.png     cumulative overrides against time steps over
                               the trials (the paper's figure), per test task
  loss_curves.png              D_test loss and the weighted train loss
                               against Adapt iterations, last trial, first seed
  p_on_track_<task>_<arm>.png  P of every training sample along its
                               trajectory, one panel per train task
  p_across_trials_<task>_<arm>.png  the sorted P after each trial
  p_mass_per_task.png          the P mass per train task, per test task and arm
Needs matplotlib (Debian's python3-matplotlib for /usr/bin/python3) and the
standard library only.
"""
import collections
import csv
import math
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read(directory, name):
    path = os.path.join(directory, name)
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def mean_std(values):
    n = len(values)
    if n == 0:
        return float("nan"), 0.0
    m = sum(values) / n
    s = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return m, s


def ordered(values):
    seen = []
    for v in values:
        if v not in seen:
            seen.append(v)
    return seen


def grid(n):
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.9 * rows), squeeze=False)
    flat = [a for row in axes for a in row]
    for a in flat[n:]:
        a.axis("off")
    return fig, flat


def label(ax, title, xlabel, ylabel, legend_size=8):
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)


def save(fig, directory, name, written):
    fig.tight_layout()
    fig.savefig(os.path.join(directory, name), dpi=110)
    plt.close(fig)
    written.append(name)


def accuracy_vs_trials(d, results, written):
    rows = [r for r in results if r["table"] == "evaluation" and r["metric"] == "accuracy"]
    tasks = ordered(r["task"] for r in rows)
    if not tasks:
        return
    fig, axes = grid(len(tasks))
    for ax, task in zip(axes, tasks):
        arms = [a for a in ordered(r["arm"] for r in rows if r["task"] == task) if a != "theta*"]
        for arm in arms:
            by_trials = collections.defaultdict(list)
            for r in rows:
                if r["task"] == task and r["arm"] == arm:
                    by_trials[int(r["trials"])].append(100 * float(r["value"]))
            xs = sorted(by_trials)
            stats = [mean_std(by_trials[x]) for x in xs]
            ax.errorbar(xs, [s[0] for s in stats], yerr=[s[1] for s in stats], marker="o", capsize=3, label=arm)
        label(ax, task, "trials", "accuracy on held-out seeds, %")
    save(fig, d, "accuracy_vs_trials.png", written)


def cumulative_overrides(d, episodes, overrides, written):
    trials = [e for e in episodes if e["phase"] == "trial"]
    tasks = ordered(e["task"] for e in trials)
    if not tasks:
        return
    fig, axes = grid(len(tasks))
    for ax, task in zip(axes, tasks):
        for i, arm in enumerate(ordered(e["arm"] for e in trials if e["task"] == task)):
            colour = "C%d" % i
            for j, seed in enumerate(ordered(e["seed"] for e in trials if e["task"] == task and e["arm"] == arm)):
                total = sum(int(e["steps"]) for e in trials
                            if e["task"] == task and e["arm"] == arm and e["seed"] == seed)
                steps = sorted(int(o["time_step"]) for o in overrides
                               if o["task"] == task and o["arm"] == arm and o["seed"] == seed)
                xs = [0] + steps + [total]
                ys = [0] + list(range(1, len(steps) + 1)) + [len(steps)]
                ax.step(xs, ys, where="post", color=colour, alpha=0.9 if j == 0 else 0.45,
                        label=arm if j == 0 else None)
        label(ax, task, "time steps over the trials", "cumulative overrides")
    save(fig, d, "cumulative_overrides.png", written)


def loss_curves(d, progress, written):
    if not progress:
        return
    first_seed = progress[0]["seed"]
    rows = [p for p in progress if p["seed"] == first_seed]
    tasks = ordered(p["task"] for p in rows)
    fig, axes = grid(len(tasks))
    for ax, task in zip(axes, tasks):
        for i, arm in enumerate(ordered(p["arm"] for p in rows if p["task"] == task)):
            mine = [p for p in rows if p["task"] == task and p["arm"] == arm]
            last = max(int(p["trial"]) for p in mine)
            mine = [p for p in mine if int(p["trial"]) == last]
            xs = [int(p["iteration"]) for p in mine]
            ax.plot(xs, [float(p["test_loss"]) for p in mine], color="C%d" % i, label="%s D_test" % arm)
            train = [float(p["weighted_train_loss"]) for p in mine]
            if any(t > 0 for t in train):
                ax.plot(xs, train, color="C%d" % i, linestyle="--", label="%s D_train (weighted)" % arm)
        label(ax, "%s, last trial, seed %s" % (task, first_seed), "Adapt iteration", "loss (NLL per sample)", 7)
    save(fig, d, "loss_curves.png", written)


def weights_plots(d, weights, positions, written):
    if not weights:
        return
    where = {}
    for p in positions:
        where[(p["seed"], p["episode_id"], p["step"])] = (float(p["x"]), float(p["y"]))
    seed = weights[0]["seed"]
    mine = [w for w in weights if w["seed"] == seed]
    for task in ordered(w["task"] for w in mine):
        for arm in ordered(w["arm"] for w in mine if w["task"] == task):
            rows = [w for w in mine if w["task"] == task and w["arm"] == arm]
            trials = sorted({int(w["trial"]) for w in rows})
            last = [w for w in rows if int(w["trial"]) == trials[-1]]
            n = len(last)
            train_tasks = ordered(w["train_task"] for w in last)
            fig, axes = grid(len(train_tasks))
            vmin = math.log10(1.0 / n) - 2
            vmax = max(math.log10(max(float(w["P"]) for w in last)), vmin + 1e-3)
            scatter = None
            for ax, tt in zip(axes, train_tasks):
                pts = [(where.get((seed, w["episode_id"], w["step"])), float(w["P"])) for w in last
                       if w["train_task"] == tt]
                pts = [(xy, p) for xy, p in pts if xy is not None]
                pts.sort(key=lambda t: t[1])  # heaviest on top
                if pts:
                    scatter = ax.scatter([xy[0] for xy, _ in pts], [xy[1] for xy, _ in pts], s=3,
                                         c=[math.log10(max(p, 1e-30)) for _, p in pts], cmap="viridis",
                                         vmin=vmin, vmax=vmax)
                ax.set_title("%s (mass %.3f)" % (tt, sum(float(w["P"]) for w in last if w["train_task"] == tt)))
                ax.set_aspect("equal")
                ax.set_xticks([])
                ax.set_yticks([])
            if scatter is not None:
                fig.colorbar(scatter, ax=axes[: len(train_tasks)], label="log10 P (uniform = %.2f)" % math.log10(1.0 / n),
                             shrink=0.8)
            fig.suptitle("P over the training samples along their trajectories: %s, %s, after trial %d, seed %s"
                         % (task, arm, trials[-1], seed), fontsize=10)
            fig.savefig(os.path.join(d, "p_on_track_%s_%s.png" % (task, arm)), dpi=110)
            plt.close(fig)
            written.append("p_on_track_%s_%s.png" % (task, arm))

            fig, ax = plt.subplots(figsize=(6.5, 4))
            for t in trials:
                ps = sorted((float(w["P"]) for w in rows if int(w["trial"]) == t), reverse=True)
                ess = 1.0 / sum(p * p for p in ps) if ps else 0.0
                ax.plot(range(1, len(ps) + 1), ps, label="after trial %d (ESS %.1f)" % (t, ess))
            ax.set_xscale("log")
            ax.set_yscale("log")
            label(ax, "P across trials: %s, %s, seed %s" % (task, arm, seed), "training samples, heaviest first", "P")
            save(fig, d, "p_across_trials_%s_%s.png" % (task, arm), written)


def mass_per_task(d, results, written):
    rows = [r for r in results if r["table"] == "adapt" and r["metric"].startswith("mass:")]
    if not rows:
        return
    last = max(int(r["trials"]) for r in rows)
    rows = [r for r in rows if int(r["trials"]) == last]
    groups = ordered((r["task"], r["arm"]) for r in rows)
    train_tasks = ordered(r["metric"][5:] for r in rows)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.4 * len(groups) + 2), 4))
    width = 0.8 / max(1, len(train_tasks))
    for i, tt in enumerate(train_tasks):
        means = [mean_std([float(r["value"]) for r in rows
                           if (r["task"], r["arm"]) == g and r["metric"] == "mass:" + tt])[0] for g in groups]
        ax.bar([k + i * width for k in range(len(groups))], means, width, label=tt)
    ax.set_xticks([k + 0.4 - width / 2 for k in range(len(groups))])
    ax.set_xticklabels(["%s\n%s" % g for g in groups], fontsize=8)
    ax.set_ylabel("P mass after trial %d" % last)
    ax.set_title("Where the importance weights went, per train task")
    ax.legend(fontsize=8)
    save(fig, d, "p_mass_per_task.png", written)


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    d = sys.argv[1]
    results = read(d, "results.csv")
    if not results:
        sys.exit("%s: no results.csv" % d)
    written = []
    accuracy_vs_trials(d, results, written)
    cumulative_overrides(d, read(d, "episodes.csv"), read(d, "overrides.csv"), written)
    loss_curves(d, read(d, "adapt_progress.csv"), written)
    weights_plots(d, read(d, "weights.csv"), read(d, "positions.csv"), written)
    mass_per_task(d, results, written)
    print("wrote %s" % ", ".join(written))


if __name__ == "__main__":
    main()

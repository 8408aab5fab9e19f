#!/usr/bin/env python3
"""Plots what `fkd-eval` wrote (scripts/experiments runs it):

  fig3_<path>_<tag>.png   driven traces of every controller at every speed over the path (paper Fig. 3);
                          one figure per path and follow experiment (TAG.json in DIR)
  fig4_<path>.png         Hausdorff distance and mean distance against speed, one line per controller,
                          every follow experiment of DIR together (paper Fig. 4); x = failed run
  fig6_connect.png        the optimal-connectivity traces and their speed over time (paper Fig. 6)

usage: .venv/bin/python3 scripts/plot/experiments.py DIR OUTDIR [--follow TAG]... [--connect TAG]...
       (defaults: --follow follow --follow beyond --connect connect, those that exist)
"""
import csv
import json
import math
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COLORS = {
    "optim-fkd": "tab:blue",
    "ikd": "tab:orange",
    "pure-pursuit": "tab:green",
    "optim-bicycle": "tab:purple",
    "optim-oracle": "tab:gray",
}
ORDER = ["optim-fkd", "ikd", "pure-pursuit", "optim-bicycle", "optim-oracle"]
DPI = 100


def read_csv(fn):
    with open(fn) as f:
        rows = [l for l in f if l.strip() and not l.startswith("#")]
    return list(csv.DictReader(rows))


def read_path(fn):
    rows = read_csv(fn)
    return [float(r["x"]) for r in rows], [float(r["y"]) for r in rows]


def read_trace(d, rel):
    if not rel or not os.path.exists(os.path.join(d, rel)):
        return [], [], [], []
    rows = read_csv(os.path.join(d, rel))
    return tuple([float(r[k]) for r in rows] for k in ("t_s", "x", "y", "vx"))


def save(fig, out, name):
    """Lays out, writes `out/name` and closes the figure; returns the file written."""
    fig.tight_layout()
    fn = os.path.join(out, name)
    fig.savefig(fn, dpi=DPI)
    plt.close(fig)
    return fn


def ordered(names):
    return sorted(set(names), key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER))


def fig3(d, out, tag, e):
    written = []
    runs = e["runs"]
    for path in dict.fromkeys(r["path"] for r in runs):
        rs = [r for r in runs if r["path"] == path]
        ctrls = ordered(r["controller"] for r in rs)
        speeds = sorted(set(r["speed_mps"] for r in rs))
        px, py = read_path(rs[0]["path_file"])
        fig, axes = plt.subplots(
            len(ctrls), len(speeds), figsize=(2.1 * len(speeds) + 0.6, 1.35 * len(ctrls) + 0.6), squeeze=False
        )
        for i, c in enumerate(ctrls):
            for j, v in enumerate(speeds):
                ax = axes[i][j]
                ax.plot(px + px[:1], py + py[:1], color="0.75", lw=2.5)
                r = next((r for r in rs if r["controller"] == c and r["speed_mps"] == v), None)
                if r is not None:
                    _, x, y, _ = read_trace(d, r.get("trace_file"))
                    ax.plot(x, y, color=COLORS.get(c, "k"), lw=0.7)
                    if r["status"] == "ok":
                        label = f"H {r['mean']['hausdorff_m']:.3f} m"
                        col = "k"
                    else:
                        label = r["status"].upper()
                        col = "tab:red"
                    ax.set_title(f"{v:g} m/s: {label}", fontsize=7, color=col, pad=2)
                ax.set_aspect("equal")
                ax.set_xticks([])
                ax.set_yticks([])
                xmin, xmax, ymin, ymax = min(px), max(px), min(py), max(py)
                ax.set_xlim(xmin - 1.2, xmax + 1.2)
                ax.set_ylim(ymin - 1.2, ymax + 1.2)
                if j == 0:
                    ax.set_ylabel(c, fontsize=8, color=COLORS.get(c, "k"))
        fig.suptitle(f"{path}: driven ground truth over the path (grey), every lap ({tag})", fontsize=9)
        written.append(save(fig, out, f"fig3_{path}_{tag}.png"))
    return written


def fig4(d, out, exps):
    runs = [r for e in exps for r in e["runs"]]
    if not runs:
        return []
    written = []
    for path in dict.fromkeys(r["path"] for r in runs):
        rs = [r for r in runs if r["path"] == path]
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        for k, (key, label) in enumerate([("hausdorff_m", "Hausdorff distance [m]"), ("mean_distance_m", "mean distance [m]")]):
            ax = axes[k]
            top = 0.0
            for c in ordered(r["controller"] for r in rs):
                cr = sorted((r for r in rs if r["controller"] == c), key=lambda r: r["speed_mps"])
                ok = [(r["speed_mps"], r["mean"][key]) for r in cr if r["status"] == "ok"]
                top = max([top] + [y for _, y in ok])
                ax.plot([x for x, _ in ok], [y for _, y in ok], marker="o", ms=3, color=COLORS.get(c, "k"), label=c)
            ymax = min(max(top * 1.15, 0.25), 1.05)
            for k2, c in enumerate(ordered(r["controller"] for r in rs)):
                bad = [r["speed_mps"] for r in rs if r["controller"] == c and r["status"] != "ok"]
                ax.plot(bad, [ymax * (0.97 - 0.05 * k2)] * len(bad), "x", color=COLORS.get(c, "k"), ms=6, mew=2)
            if key == "hausdorff_m":
                ax.axhline(0.2, color="tab:red", lw=0.8, ls="--", label="0.2 m (paper's claim)")
            ax.set_ylim(0, ymax)
            ax.set_xlabel("desired speed [m/s]")
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{path}: mean over laps; x at the top (one row per controller) = failed (left the path by > 1 m) or incomplete", fontsize=9)
        written.append(save(fig, out, f"fig4_{path}.png"))
    return written


def fig6(d, out, exps):
    runs = [r for e in exps for r in e["runs"]]
    if not runs:
        return []
    e = exps[0]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1, 1.3]})
    ax = axes[0]
    if os.path.exists(e["racing_line"]):
        lx, ly = read_path(e["racing_line"])
        ax.plot(lx, ly, color="0.75", lw=2.5, ls="--", label="racing line (IKD)")
    for (x, y, th), name in [(e["start"], "start"), (e["goal"], "goal")]:
        ax.annotate("", xy=(x + 0.6 * math.cos(th), y + 0.6 * math.sin(th)), xytext=(x, y),
                    arrowprops=dict(arrowstyle="->", color="k", lw=1.5))
        ax.plot([x], [y], "ko", ms=4)
        ax.text(x + 0.15, y - 0.35, name, fontsize=8)
    for r in sorted(runs, key=lambda r: ORDER.index(r["controller"]) if r["controller"] in ORDER else 9):
        t, x, y, v = read_trace(d, r.get("trace_file"))
        c = r["controller"]
        ttg = r["time_to_goal_s"]
        lab = f"{c}: {ttg:.2f} s" if ttg is not None else f"{c}: not reached"
        ax.plot(x, y, color=COLORS.get(c, "k"), lw=1.2, label=lab)
        if t:
            t0 = next((ti for ti, vi in zip(t, v) if abs(vi) > 0.02), t[0])
            axes[1].plot([ti - t0 for ti in t], v, color=COLORS.get(c, "k"), lw=1.2, label=c)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower center")
    ax.set_title("driven paths (time to goal)", fontsize=9)
    axes[1].set_xlabel("time since the first motion [s]")
    axes[1].set_ylabel("forward speed vx [m/s]")
    axes[1].grid(True, alpha=0.3)
    axes[1].legend(fontsize=7)
    axes[1].set_xlim(left=-0.5)
    fig.suptitle("Optimal connectivity: (0, 0) heading pi/2 at rest -> (-5, 0) heading 3 pi/2 at rest", fontsize=9)
    return [save(fig, out, "fig6_connect.png")]


def main(argv):
    if len(argv) < 3 or argv[1] in ("-h", "--help"):
        print(__doc__.strip(), file=sys.stderr)
        return 0 if len(argv) > 1 and argv[1] in ("-h", "--help") else 2
    d, out = argv[1], argv[2]
    follow = [argv[i + 1] for i, a in enumerate(argv) if a == "--follow"] or ["follow", "beyond"]
    connect = [argv[i + 1] for i, a in enumerate(argv) if a == "--connect"] or ["connect", "connect_oracle"]
    os.makedirs(out, exist_ok=True)

    def load(tag):
        fn = os.path.join(d, f"{tag}.json")
        if not os.path.exists(fn):
            return None
        with open(fn) as f:
            return json.load(f)

    written = []
    fexps = [(t, e) for t in follow if (e := load(t)) is not None]
    for tag, e in fexps:
        written += fig3(d, out, tag, e)
    written += fig4(d, out, [e for _, e in fexps])
    written += fig6(d, out, [e for t in connect if (e := load(t)) is not None])
    for w in written:
        print(f"wrote {w}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

#!/usr/bin/env python3
"""The friction-limit sweep's report (scripts/limit-sweep runs it): from DIR/limit.json (fkd-eval follow),

  OUTDIR/limit_speed.png   per controller, against the requested speed: the worst Hausdorff distance over the
                           paths (x = a failed run at that speed) and the mean lap time relative to the oracle's
                           on the same path and speed (where both completed)
  OUTDIR/LIMIT.md          the table behind it: per controller and speed, runs completed, worst and mean Hausdorff,
                           lap time / oracle lap time

usage: .venv/bin/python3 scripts/plot/limit.py DIR OUTDIR
"""
import json
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ORDER = ["optim-fkd", "optim-oracle", "optim-bicycle", "pure-pursuit", "ikd-pursuit", "ikd"]


def main(src, dst):
    with open(os.path.join(src, "limit.json")) as f:
        runs = json.load(f)["runs"]
    os.makedirs(dst, exist_ok=True)
    speeds = sorted({r["speed_mps"] for r in runs})
    ctrls = [c for c in ORDER if any(r["controller"] == c for r in runs)]
    ctrls += sorted({r["controller"] for r in runs} - set(ctrls))
    oracle = {(r["path"], r["speed_mps"]): r["mean"]["lap_time_s"]
              for r in runs if r["controller"] == "optim-oracle" and r["status"] == "ok"}
    rows = []
    fig, (ax_h, ax_t) = plt.subplots(1, 2, figsize=(11, 4.2))
    for c in ctrls:
        xs, hs, fx, tx, ts = [], [], [], [], []
        for v in speeds:
            rs = [r for r in runs if r["controller"] == c and r["speed_mps"] == v]
            if not rs:
                continue
            ok = [r for r in rs if r["status"] == "ok"]
            worst = max((r["worst_hausdorff_m"] for r in ok), default=float("nan"))
            mean = sum(r["mean"]["hausdorff_m"] for r in ok) / len(ok) if ok else float("nan")
            ratios = [r["mean"]["lap_time_s"] / oracle[(r["path"], v)] for r in ok if (r["path"], v) in oracle]
            ratio = max(ratios) if ratios else float("nan")
            rows.append((c, v, len(ok), len(rs), worst, mean, ratio))
            if len(ok) < len(rs):
                fx.append(v)
            elif ok:
                xs.append(v)
                hs.append(worst)
            if ratios:
                tx.append(v)
                ts.append(ratio)
        line = ax_h.plot(xs, hs, "o-", label=c)[0]
        if fx:
            ax_h.plot(fx, [0.0] * len(fx), "x", color=line.get_color(), markersize=9)
        if ts and c != "optim-oracle":
            ax_t.plot(tx, ts, "o-", label=c, color=line.get_color())
    ax_h.set_xlabel("requested speed [m/s]")
    ax_h.set_ylabel("worst Hausdorff over the paths [m]\n(x at 0: a run failed)")
    ax_h.axhline(0.2, color="k", lw=0.6, ls=":")
    ax_h.legend(fontsize=8)
    ax_t.set_xlabel("requested speed [m/s]")
    ax_t.set_ylabel("slowest lap time / oracle's (same path, speed)")
    ax_t.axhline(1.1, color="k", lw=0.6, ls=":")
    if ax_t.get_legend_handles_labels()[0]:
        ax_t.legend(fontsize=8)
    else:
        ax_t.text(0.5, 0.5, "no oracle laps to compare with", ha="center", transform=ax_t.transAxes)
    fig.tight_layout()
    fig.savefig(os.path.join(dst, "limit_speed.png"), dpi=100)
    f3 = lambda x: "" if x != x else f"{x:.3f}"  # noqa: E731 (NaN: empty)
    f2 = lambda x: "" if x != x else f"{x:.2f}"  # noqa: E731
    md = ["| controller | v [m/s] | runs ok | worst Hausdorff [m] | mean Hausdorff [m] | slowest lap / oracle's |",
          "|---|---|---|---|---|---|"]
    for c, v, ok, n, worst, mean, ratio in rows:
        md.append(f"| {c} | {v:g} | {ok}/{n} | {f3(worst)} | {f3(mean)} | {f2(ratio)} |")
    with open(os.path.join(dst, "LIMIT.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])

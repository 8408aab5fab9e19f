#!/usr/bin/env python3
"""Plots fkd-evaluate's evaluation.json: median open-loop position and heading error against the horizon,
one column per band with windows (a band without any, e.g. reversing in data that never reverses, is left out),
one line per model.

usage: .venv/bin/python3 scripts/plot/evaluation.py DIR/evaluation.json OUT.png
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(argv):
    if len(argv) != 3 or argv[1] in ("-h", "--help"):
        print(__doc__.strip(), file=sys.stderr)
        return 2 if len(argv) != 2 else 0
    with open(argv[1]) as f:
        e = json.load(f)
    bands = [b for b in e["bands"] if b["windows"] > 0]
    if not bands:
        sys.exit(f"{argv[1]}: no band has any window (nothing to plot)")
    fig, axes = plt.subplots(2, len(bands), figsize=(4 * len(bands), 6.5), sharex=True, squeeze=False)
    for j, b in enumerate(bands):
        for m in b["models"]:
            hs = [h["horizon_s"] for h in m["horizons"]]
            axes[0][j].plot(hs, [h["pos_median_m"] for h in m["horizons"]], marker="o", label=m["model"])
            axes[1][j].plot(hs, [h["heading_median_rad"] for h in m["horizons"]], marker="o", label=m["model"])
        axes[0][j].set_title(f"{b['band']} ({b['windows']} windows)")
        axes[1][j].set_xlabel("horizon [s]")
        for i in range(2):
            axes[i][j].set_yscale("log")
            axes[i][j].grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("median position error [m]")
    axes[1][0].set_ylabel("median heading error [rad]")
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Open-loop rollout error on the validation trajectories")
    fig.tight_layout()
    fig.savefig(argv[2], dpi=110)
    print(f"wrote {argv[2]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

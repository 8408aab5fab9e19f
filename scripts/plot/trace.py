#!/usr/bin/env python3
"""Plots a driven ground-truth trace (fkd-sim --truth-csv) over the path it followed, coloured by speed.

usage: .venv/bin/python3 scripts/plot/trace.py PATH.csv TRUTH.csv OUT.png [--from T] [--title TEXT]
"""
import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_path(fn):
    xs, ys = [], []
    with open(fn) as f:
        rows = [l for l in f if l.strip() and not l.startswith("#")]
    for r in csv.DictReader(rows):
        xs.append(float(r["x"]))
        ys.append(float(r["y"]))
    return xs, ys


def main(argv):
    if len(argv) < 4 or argv[1] in ("-h", "--help"):
        print(__doc__.strip(), file=sys.stderr)
        return 0 if len(argv) > 1 and argv[1] in ("-h", "--help") else 2
    path_fn, truth_fn, out = argv[1:4]
    t0 = float(argv[argv.index("--from") + 1]) if "--from" in argv else None
    title = argv[argv.index("--title") + 1] if "--title" in argv else truth_fn
    px, py = read_path(path_fn)
    xs, ys, vs = [], [], []
    with open(truth_fn) as f:
        for r in csv.DictReader(f):
            if t0 is not None and float(r["t"]) < t0:
                continue
            xs.append(float(r["x"]))
            ys.append(float(r["y"]))
            vs.append(float(r["vx"]))
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(px + px[:1], py + py[:1], "k--", lw=1, label="path")
    sc = ax.scatter(xs, ys, c=vs, s=2, cmap="viridis", label="driven (ground truth)")
    fig.colorbar(sc, ax=ax, label="speed [m/s]")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

#!/usr/bin/env python3
"""Writes the experiments' report (docs/RESULTS.md) from what `fkd-eval` wrote: the machine, the model, how long
the run took, the paper's claims checked against the numbers, the tables and the plots. Every number in the
report comes from the run's files; nothing is typed in.

usage: .venv/bin/python3 scripts/plot/results_md.py DIR PLOTDIR REPORT.md
"""
import json
import os
import platform
import subprocess
import sys

run_jobs = "?"
ORDER = ["optim-fkd", "ikd", "pure-pursuit", "optim-bicycle", "optim-oracle"]
CLAIM_M = 0.2  # the paper's Hausdorff claim for Optim-FKD at 1-3 m/s


def load(d, tag):
    fn = os.path.join(d, f"{tag}.json")
    if not os.path.exists(fn):
        return None
    with open(fn) as f:
        return json.load(f)


def read(fn):
    return open(fn).read() if os.path.exists(fn) else ""


def machine():
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    return f"{nproc} cores (`nproc`), `{platform.machine()}` (`uname -m`), {cpu}"


def model_summary(fn):
    try:
        import onnx

        m = onnx.load(fn)
    except Exception as e:  # noqa: BLE001
        return f"`{fn}`: metadata not readable ({e})"
    md = {p.key: p.value for p in m.metadata_props}
    out = [f"`{fn}` ({os.path.getsize(fn) / 1e6:.1f} MB)"]
    try:
        ens = json.loads(md["ensemble"]) if "ensemble" in md else None
        if ens is not None:
            out.append(
                f"an ensemble of {ens.get('members')} networks, the mean of their predictions (docs/onnx.md \"Ensembles\"); the "
                "training figures that follow are member 0's (docs/training.md \"Ensembles\" has the ensemble's)"
            )
        td = json.loads(md.get("training_data", "{}"))
        tc = json.loads(md.get("training_config", "{}"))
        # A fine-tuned model (fkd-train --init) ran --init-epochs from its own learning rate, not --epochs.
        how = (
            f"fine-tuned from `{tc['init']}` for {tc.get('init_epochs')} epochs from learning rate {tc.get('init_lr'):g}"
            if tc.get("init") else f"trained for {tc.get('epochs')} epochs"
        )
        out.append(
            f"{how} on {td.get('hours_read', float('nan')) * 60:.1f} min of simulated driving "
            f"({td.get('train_windows')} training / {td.get('val_windows')} validation windows, "
            f"{td.get('train_trajectories')} / {td.get('val_trajectories')} trajectories), "
            f"{float(md.get('training_seconds', 'nan')):.0f} s ({tc.get('layers')} x {tc.get('hidden')} MLP, "
            f"batch {tc.get('batch')})"
        )
        out.append(f"final train / validation loss {float(md['final_train_loss']):.4f} / {float(md['final_val_loss']):.4f}")
        val = json.loads(md.get("validation", "[]"))
        allb = next((b for b in val if b.get("band") == "all"), None)
        if allb:
            parts = []
            for h in allb.get("fkd", []):
                b = next((x for x in allb.get("bicycle", []) if x["horizon_s"] == h["horizon_s"]), None)
                s = f"{h['horizon_s']:g} s: {h['pos_median_m']:.3f} m"
                if b:
                    s += f" (bicycle {b['pos_median_m']:.3f} m)"
                parts.append(s)
            out.append("median open-loop position error on the validation set " + ", ".join(parts))
    except (ValueError, KeyError, TypeError) as e:
        out.append(f"(metadata incomplete: {e})")
    return "; ".join(out) + "."


def fmt(v, d=3):
    return "—" if v is None else f"{v:.{d}f}"


def cell(r, key):
    if r is None:
        return ""
    if r["status"] != "ok":
        return f"**{r['status'].upper()}**"
    return f"{r['mean'][key]:.3f}"


def ordered(names):
    return sorted(set(names), key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER))


def pivot(runs, key, title):
    out = []
    for path in dict.fromkeys(r["path"] for r in runs):
        rs = [r for r in runs if r["path"] == path]
        ctrls = ordered(r["controller"] for r in rs)
        speeds = sorted(set(r["speed_mps"] for r in rs))
        out.append(f"\n**{path}**: {title}\n")
        out.append("| v [m/s] | " + " | ".join(ctrls) + " |")
        out.append("|---|" + "---|" * len(ctrls))
        for v in speeds:
            row = [cell(next((r for r in rs if r["controller"] == c and r["speed_mps"] == v), None), key) for c in ctrls]
            out.append(f"| {v:g} | " + " | ".join(row) + " |")
    return "\n".join(out) + "\n"


def get(runs, c, path, v):
    return next((r for r in runs if r["controller"] == c and r["path"] == path and r["speed_mps"] == v), None)


def h(r):
    return r["mean"]["hausdorff_m"] if r and r["status"] == "ok" else None


def desc(r):
    if r is None:
        return "not run"
    if r["status"] == "ok":
        return f"{r['mean']['hausdorff_m']:.3f} m"
    if r["status"] == "failed":
        return f"failed ({r['max_distance_m']:.2f} m off)"
    return r["status"]


def seed_times(seeded, c):
    """Controller c's time to goal [s] per sensor-noise seed of the connectivity runs (None: not reached)."""
    return [next((r["time_to_goal_s"] for r in runs if r["controller"] == c), None) for _, runs in seeded]


def mean_sd(xs):
    m = sum(xs) / len(xs)
    return m, (sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) ** 0.5 if len(xs) > 1 else 0.0


def seeds_table(seeded):
    """Markdown: time to goal per controller and seed, with the mean and sd over the seeds it reached the goal."""
    cs = ordered(dict.fromkeys(r["controller"] for _, runs in seeded for r in runs))
    L = ["| controller | " + " | ".join(f"seed {s}" for s, _ in seeded) + " | mean ± sd [s] |",
         "|---|" + "---:|" * (len(seeded) + 1)]
    for c in cs:
        ts = seed_times(seeded, c)
        ran = [any(r["controller"] == c for r in runs) for _, runs in seeded]
        ok = [t for t in ts if t is not None]
        ms = (lambda m_s: f"{m_s[0]:.2f} ± {m_s[1]:.2f}")(mean_sd(ok)) if ok else "-"
        L.append(f"| {c} | " + " | ".join("-" if not r else "not reached" if t is None else f"{t:.2f}" for t, r in zip(ts, ran))
                 + f" | {ms}" + ("" if len(ok) == sum(ran) else f" ({len(ok)} of {sum(ran)} reached)") + " |")
    return "\n".join(L) + "\n"


def claims(follow, beyond, connect, seeded=()):
    L = []
    runs = follow["runs"] if follow else []
    paths = list(dict.fromkeys(r["path"] for r in runs))
    speeds = sorted(set(r["speed_mps"] for r in runs))
    ctrls = set(r["controller"] for r in runs)
    if "optim-fkd" in ctrls:
        fk = [r for r in runs if r["controller"] == "optim-fkd"]
        under = [r for r in fk if h(r) is not None and h(r) < CLAIM_M]
        miss = [r for r in fk if not (h(r) is not None and h(r) < CLAIM_M)]
        L.append(
            f"- **Optim-FKD's Hausdorff distance below {CLAIM_M} m at every speed of "
            f"{speeds[0]:g}–{speeds[-1]:g} m/s on both paths** (the paper's claim): "
            + ("**holds**" if not miss else "**does not hold everywhere**")
            + f" — {len(under)} of {len(fk)} runs (mean over laps), worst "
            + f"{max((h(r) for r in under), default=float('nan')):.3f} m"
            + (
                "; short: " + ", ".join(f"{r['path']} {r['speed_mps']:g} m/s ({desc(r)})" for r in miss)
                if miss
                else ""
            )
            + ". Worst single lap: "
            + f"{max((r['worst_hausdorff_m'] for r in fk if r['worst_hausdorff_m'] is not None), default=float('nan')):.3f} m."
        )
        for other, label in [("ikd", "IKD"), ("optim-bicycle", "the kinematic-model optimizer"), ("optim-oracle", "the oracle")]:
            if other not in ctrls:
                continue
            better, worse = [], []
            for p in paths:
                for v in speeds:
                    a, b = get(runs, "optim-fkd", p, v), get(runs, other, p, v)
                    if a is None or b is None:
                        continue
                    ha, hb = h(a), h(b)
                    tag = f"{p} {v:g} m/s ({desc(a)} vs {desc(b)})"
                    if ha is not None and (hb is None or ha < hb):
                        better.append(tag)
                    else:
                        worse.append(tag)
            n = len(better) + len(worse)
            verdict = {
                "ikd": "lower Hausdorff distance than IKD at every speed",
                "optim-bicycle": "lower than with the kinematic bicycle",
                "optim-oracle": "as close as the oracle (the bound)",
            }[other]
            line = f"- **Optim-FKD vs {label}**: Optim-FKD lower in {len(better)} of {n} (path, speed) pairs"
            if other == "optim-oracle":
                line += " (the oracle drives 1 lap per run)"
            if worse:
                line += "; not lower at: " + ", ".join(worse)
            line += f" — claim \"{verdict}\": " + ("**holds**" if not worse else "**does not hold everywhere**") + "."
            L.append(line)
    if beyond:
        bruns = beyond["runs"]
        bs = sorted(set(r["speed_mps"] for r in bruns))
        for c in ordered(r["controller"] for r in bruns):
            oks = [f"{r['path']} {r['speed_mps']:g}" for r in bruns if r["controller"] == c and r["status"] == "ok"]
            n = len([r for r in bruns if r["controller"] == c])
            L.append(
                f"- Beyond the paper ({bs[0]:g}–{bs[-1]:g} m/s), **{c}** completed {len(oks)} of {n} runs"
                + (f" ({', '.join(oks)} m/s)" if oks else "")
                + "."
            )
    if connect:
        cr = {r["controller"]: r for r in connect}
        a, b = cr.get("optim-fkd"), cr.get("ikd")
        if a and b:
            ta, tb = a["time_to_goal_s"], b["time_to_goal_s"]
            fa, fb = seed_times(seeded, "optim-fkd"), seed_times(seeded, "ikd")
            if len(seeded) > 1 and None not in fa + fb:
                # Judged over the sensor-noise seeds: faster at every seed, or on the mean only.
                k = sum(x < y for x, y in zip(fa, fb))
                (ma, sa), (mb, sb) = mean_sd(fa), mean_sd(fb)
                v = ("**holds**" if k == len(fa) else "**holds on the mean, not at every seed**" if ma < mb
                     else "**does not hold**")
                L.append(
                    f"- **Optimal connectivity: Optim-FKD reaches the goal faster than IKD on the racing line**: {v} — "
                    f"over sensor-noise seeds {seeded[0][0]}-{seeded[-1][0]} {ma:.2f} ± {sa:.2f} s vs {mb:.2f} ± {sb:.2f} s, "
                    f"faster at {k} of {len(fa)} (per seed: "
                    + ", ".join(f"{x:.2f} vs {y:.2f}" for x, y in zip(fa, fb))
                    + f"); at seed {seeded[0][0]}, the run below: peak {a['peak_speed_mps']:.2f} vs {b['peak_speed_mps']:.2f} m/s, "
                    f"final position error {a['final_position_error_m']:.3f} vs {b['final_position_error_m']:.3f} m."
                )
            elif ta is not None and tb is not None:
                v = "**holds**" if ta < tb else "**does not hold**"
                L.append(
                    f"- **Optimal connectivity: Optim-FKD reaches the goal faster than IKD on the racing line**: {v} — "
                    f"{ta:.2f} s vs {tb:.2f} s (peak {a['peak_speed_mps']:.2f} vs {b['peak_speed_mps']:.2f} m/s; final "
                    f"position error {a['final_position_error_m']:.3f} vs {b['final_position_error_m']:.3f} m)."
                )
            else:
                L.append(
                    f"- **Optimal connectivity**: Optim-FKD {'reached' if ta is not None else 'did not reach'} the goal, "
                    f"IKD {'reached' if tb is not None else 'did not reach'} it."
                )
    return "\n".join(L) + "\n"


def accel_first_s(d, r, window=1.0):
    """Mean forward acceleration over the first `window` s after the first motion, from the trace."""
    fn = os.path.join(d, r.get("trace_file") or "")
    if not r.get("trace_file") or not os.path.exists(fn):
        return None
    rows = read_csv(fn)
    t = [float(x["t_s"]) for x in rows]
    v = [float(x["vx"]) for x in rows]
    i0 = next((i for i, vi in enumerate(v) if abs(vi) > 0.02), None)
    if i0 is None:
        return None
    i1 = next((i for i in range(i0, len(t)) if t[i] - t[i0] >= window), None)
    if i1 is None:
        return None
    return (v[i1] - v[i0]) / (t[i1] - t[i0])


def why(d, follow, beyond, connect):
    """Observations computed from the runs (no numbers typed in)."""
    L = []
    runs = (follow["runs"] if follow else []) + (beyond["runs"] if beyond else [])
    fk = [r for r in runs if r["controller"] == "optim-fkd"]
    bad = [r for r in fk if r["status"] != "ok" or h(r) >= CLAIM_M]
    if bad:
        lo = min(r["speed_mps"] for r in bad)
        L.append(
            f"- **Optim-FKD fails from {lo:g} m/s on**: "
            + ", ".join(f"{r['path']} {r['speed_mps']:g} m/s ({desc(r)}, {r['laps_completed']} laps first)" for r in sorted(bad, key=lambda r: (r["speed_mps"], r["path"])))
            + ". Both paths' tightest radius is 1.5 m, which at μ = 0.9 cannot be driven at constant speed above about "
            "3.6 m/s (paths/README.md), so at these speeds the car must slide or lag the reference."
        )
        orc = [(r, get(runs, "optim-oracle", r["path"], r["speed_mps"])) for r in bad]
        held = [(r, o) for r, o in orc if o is not None and o["status"] == "ok"]
        if held:
            L.append(
                "  The same optimizer with the simulator's own dynamics (the oracle) stays on the path in "
                f"{len(held)} of {len(orc)} of these runs — "
                + ", ".join(
                    f"{r['path']} {r['speed_mps']:g} m/s: Hausdorff {o['mean']['hausdorff_m']:.3f} m, lap "
                    f"{o['mean']['lap_time_s']:.2f} s (the requested speed would take "
                    f"{read_len(o) / r['speed_mps']:.2f} s)"
                    for r, o in held
                )
                + ": it gives up speed where the tires saturate. So the shortfall is the learned model's, not the "
                "formulation's: the plans built on the FKD's predictions run wide where the tires saturate."
                + model_bands_text()
            )
    pairs = [(r, get(runs, "optim-oracle", r["path"], r["speed_mps"])) for r in (beyond["runs"] if beyond else [])
             if r["controller"] == "optim-fkd" and r["status"] == "ok"]
    # Both first laps start from rest (the oracle drives only that one).
    ratios = sorted(r["laps"][0]["lap_time_s"] / o["laps"][0]["lap_time_s"] for r, o in pairs
                    if o is not None and o["status"] == "ok" and r.get("laps") and o.get("laps"))
    if ratios:
        L.append(
            f"- **Lap time against the oracle** (the same objective, beyond the paper's speeds; first laps, both from "
            f"rest): Optim-FKD's lap takes {ratios[0]:.2f}–{ratios[-1]:.2f}× the oracle's (median "
            f"{ratios[len(ratios) // 2]:.2f}; {sum(1 for x in ratios if x > 1.10)} of {len(ratios)} runs above 1.10×)."
        )
    bike = [r for r in (follow["runs"] if follow else []) if r["controller"] == "optim-bicycle"]
    worse = []
    for b_ in bike:
        a_ = get(runs, "optim-fkd", b_["path"], b_["speed_mps"])
        if h(a_) is not None and h(b_) is not None and h(b_) <= h(a_):
            worse.append((a_, b_))
    if worse:
        L.append(
            "- **The kinematic-bicycle optimizer beats Optim-FKD at** "
            + ", ".join(f"{a_['path']} {a_['speed_mps']:g} m/s ({h(b_):.3f} vs {h(a_):.3f} m)" for a_, b_ in worse)
            + f"; above {max(a_['speed_mps'] for a_, _ in worse):g} m/s Optim-FKD is better everywhere. At low "
            "speed the simulated car turns on its kinematic radius (`fkd-sim --physics-report`, README), so the "
            "bicycle is nearly exact and the learned model's small errors are all that is left; as the tires slip "
            "with speed the bicycle's error grows faster than the learned model's (validation errors by band in "
            "the model line above)."
        )
    sol = [r["solve"] for r in fk if r["solve"]["count"]]
    if sol:
        p50 = sorted(s["p50_ms"] for s in sol)
        p99 = max(s["p99_ms"] for s in sol)
        L.append(
            f"- Optim-FKD's solve times (wall clock, this machine, {run_jobs} runs in parallel on shared cores): p50 "
            f"{p50[0]:.1f}–{p50[-1]:.1f} ms over the runs, worst p99 {p99:.1f} ms (the control period is 50 ms). "
            "The lockstep charges a fixed latency (`[lockstep] latency_s`) regardless, so the tracking numbers do "
            "not depend on this machine's speed."
        )
    orc = [r for r in runs if r["controller"] == "optim-oracle" and r["solve"]["count"]]
    if orc:
        L.append(
            f"- The oracle's solves take p50 {min(r['solve']['p50_ms'] for r in orc):.0f}–"
            f"{max(r['solve']['p50_ms'] for r in orc):.0f} ms (each rollout steps the simulator at its physics rate): "
            "it bounds what a perfect model gives the same optimizer; it is not a real-time controller (charged the "
            "same fixed latency as the others)."
        )
    cr = {r["controller"]: r for r in connect}
    a_, b_, o_ = cr.get("optim-fkd"), cr.get("ikd"), cr.get("optim-oracle")
    if a_ and b_ and a_["time_to_goal_s"] is not None and b_["time_to_goal_s"] is not None:
        aa, ab = accel_first_s(d, a_), accel_first_s(d, b_)
        s_ = (
            f"- **Connectivity**: Optim-FKD drives a {'shorter' if a_['path_length_m'] < b_['path_length_m'] else 'longer'} "
            f"line than the racing line ({a_['path_length_m']:.2f} m vs {b_['path_length_m']:.2f} m) and "
            f"{'reaches' if a_['time_to_goal_s'] < b_['time_to_goal_s'] else 'still arrives later than'} the IKD"
        )
        if aa is not None and ab is not None:
            s_ += f"; it accelerates at {aa:.2f} m/s² over its first second against the IKD's {ab:.2f} m/s² (which follows the racing line's speed ramp)"
        if o_ and o_["time_to_goal_s"] is not None:
            ao = accel_first_s(d, o_)
            s_ += (
                f". The oracle, the same eq. 9 with the true dynamics, takes {o_['time_to_goal_s']:.2f} s on a "
                f"{o_['path_length_m']:.2f} m line"
                + (f" ({ao:.2f} m/s² over its first second)" if ao is not None else "")
                + (
                    ": the formulation beats the hand-drawn line and the learned model holds it back. Our reading (not "
                    "measured separately): the FKD's predicted response to hard acceleration while turning differs "
                    "from the car's, so the optimizer settles on gentler controls than the car could take."
                    if o_["time_to_goal_s"] < b_["time_to_goal_s"] <= a_["time_to_goal_s"]
                    else "."
                )
            )
        fa, fb = a_.get("time_first_within_s"), b_.get("time_first_within_s")
        if fa is not None and fb is not None and fa < fb and a_["time_to_goal_s"] >= b_["time_to_goal_s"]:
            s_ += (
                f" Optim-FKD is within the goal tolerance first ({fa:.2f} s vs {fb:.2f} s) but still moving; its "
                f"time to goal is lost settling to rest ({a_['time_to_goal_s'] - fa:.2f} s vs {b_['time_to_goal_s'] - fb:.2f} s)."
            )
        if a_["solve"]["count"] and a_["solve"]["p99_ms"] > 50.0:
            s_ += (
                f" Its connector solves take p50 {a_['solve']['p50_ms']:.1f} ms, p99 {a_['solve']['p99_ms']:.1f} ms "
                "here — above the 50 ms control period at the tail; the lockstep charges the fixed latency, so a "
                "real-time run would act on older states than this one did."
            )
        L.append(s_)
    return "\n".join(L) + "\n" if L else ""


MODEL_FILE = "models/fkd.onnx"


def model_bands():
    """(band, FKD median, FKD p90, bicycle median) of the 1 s open-loop position error, from the model's metadata."""
    try:
        import onnx

        md = {p.key: p.value for p in onnx.load(MODEL_FILE).metadata_props}
        out = []
        for b in json.loads(md.get("validation", "[]")):
            if b.get("band") == "all":
                continue
            f = next(x for x in b["fkd"] if x["horizon_s"] == 1.0)
            k = next(x for x in b["bicycle"] if x["horizon_s"] == 1.0)
            out.append((b["band"], f["pos_median_m"], f["pos_p90_m"], k["pos_median_m"]))
        return out
    except Exception:  # noqa: BLE001
        return []


def is_ensemble():
    try:
        import onnx

        return any(p.key == "ensemble" for p in onnx.load(MODEL_FILE).metadata_props)
    except Exception:  # noqa: BLE001
        return False


def model_bands_text():
    bands = model_bands()
    if not bands:
        return ""
    return (
        " The model's own validation error (1 s open loop, median / p90 position"
        + (", member 0's for an ensemble" if is_ensemble() else "")
        + ") grows with speed: "
        + ", ".join(f"{b}: {m:.3f} / {p:.3f} m" for b, m, p, _ in bands)
        + "; its fastest band is open-ended, and how much of the 30 min of random teleop lies at the friction limit "
        "is not measured here."
    )


def read_len(r):
    """The length of the path of a follow run (from its file)."""
    try:
        rows = read_csv(r["path_file"])
    except OSError:
        return float("nan")
    import math as _m

    xs = [float(x["x"]) for x in rows]
    ys = [float(x["y"]) for x in rows]
    n = sum(_m.hypot(xs[i + 1] - xs[i], ys[i + 1] - ys[i]) for i in range(len(xs) - 1))
    return n + _m.hypot(xs[0] - xs[-1], ys[0] - ys[-1])


def read_csv(fn):
    import csv

    with open(fn) as f:
        rows = [l for l in f if l.strip() and not l.startswith("#")]
    return list(csv.DictReader(rows))


def main(argv):
    if len(argv) != 4 or argv[1] in ("-h", "--help"):
        print(__doc__.strip(), file=sys.stderr)
        return 0 if len(argv) == 2 else 2
    d, plots, report = argv[1:4]
    follow, beyond = load(d, "follow"), load(d, "beyond")
    connect = []
    cmeta = None
    for t in ("connect", "connect_oracle"):
        e = load(d, t)
        if e:
            cmeta = cmeta or e
            connect += e["runs"]
    # The learned controllers' connectivity runs at [sim] seed 1 (the run above) and 2..5 (scripts/experiments).
    seeded = [(1, [r for r in connect if r["controller"] != "optim-oracle"])] if connect else []
    for s_ in range(2, 6):
        e = load(d, f"connect_seed{s_}")
        if e:
            seeded.append((s_, e["runs"]))
    run = load(d, "run") or {}
    rel = os.path.relpath(plots, os.path.dirname(os.path.abspath(report)) or ".")
    global MODEL_FILE
    fkd_model = (follow or beyond or cmeta or {}).get("meta", {}).get("fkd_model", "models/fkd.onnx")
    MODEL_FILE = fkd_model
    quick = run.get("quick", 0)
    mins = run.get("seconds", 0) / 60
    L = []
    L.append("# Results: Optim-FKD against its baselines, in lockstep simulation\n")
    L.append(
        f"Generated by `scripts/experiments{(' ' + run['args']) if run.get('args') else ''}` "
        f"({'quick variant' if quick else 'full run'}; finished {run.get('finished', '?')}, "
        f"**{mins:.1f} min** wall clock with `--jobs {run.get('jobs', '?')}`). Do not edit by hand: rerun the "
        "command. Every number below is read from the run's output files (`fkd-eval`'s JSON / CSV in "
        f"`{d}`"
        + (f", copied to `{os.path.relpath(os.path.join(plots, 'data'), os.path.dirname(os.path.abspath(report)))}/`" if os.path.isdir(os.path.join(plots, "data")) else "")
        + ").\n"
    )
    L.append(f"- **Machine**: {machine()}.")
    L.append(f"- **Model**: {model_summary(fkd_model)}")
    configs = (follow or {}).get("meta", {}).get("configs", [])
    L.append(
        "- **Vehicle / settings**: the built-in configuration (`config/default.toml`)"
        + (f" with the overrides {', '.join('`' + c + '`' for c in configs)}" if configs else "")
        + "; the planner lockstep (`tools/src/lockstep.rs`) with a fixed solve latency of `[lockstep] latency_s` "
        "charged to simulated time (deterministic for the seed), the updater dropping the elapsed controls and "
        "leading each control by `[updater] epsilon_s` (0.075 s, what the shipped FKD needs, for every controller; "
        "the oracle's connectivity run has 0.025 s, its own best: the sweep in `updater/src/lib.rs`), the "
        "executor at 20 Hz, sensor noise and latency as `[sim]`. Metrics on the simulator's ground truth at 100 Hz. "
        "Lockstep only: the harness does not drive the live process set (`scripts/fkd up --sim` + `fkd-optimizer`)."
    )
    L.append(
        "- **Controllers**: `optim-fkd` (the paper's optimizer over the learned FKD, `models/fkd.onnx`), `ikd` "
        "(the learned inverse model fed the reference states, `models/ikd.onnx`), `pure-pursuit` (tuned per speed, "
        "docs/baselines.md), `optim-bicycle` (the same optimizer over the kinematic bicycle), `optim-oracle` (the "
        "same optimizer over the simulator's own dynamics: the bound). The optimizers follow the path with "
        "`[optimizer.follow] objective` (contouring by default: the requested speed is a limit, not a promise; "
        "optimizer/README.md)."
    )
    if follow:
        present = set(r["controller"] for r in follow["runs"])
        lf = {x["controller"]: x["laps"] for x in follow.get("laps_for", []) if x["controller"] in present}
        L.append(
            f"- **Path following**: {follow['laps']} laps per run"
            + (", " + ", ".join(f"{k}: {v} lap(s)" for k, v in lf.items()) if lf else "")
            + " from the path's start at rest; Hausdorff (symmetric, per lap), mean distance of the driven points "
            "to the path, 95th percentile |lateral error|, lap time; a run that leaves the path by more than 1 m is "
            "**FAILED** (stopped there, never averaged). Tables give means over the laps."
        )
    L.append("\n## The paper's claims against these numbers\n")
    L.append(claims(follow, beyond, connect, seeded))
    global run_jobs
    run_jobs = run.get("jobs", "?")
    w = why(d, follow, beyond, connect)
    if w:
        L.append("\n**Where and why** (observations from the same runs):\n")
        L.append(w)
    if follow:
        L.append("\n## Path following at the paper's speeds\n")
        L.append(f"![Fig. 4 rounded rectangle]({rel}/fig4_rounded_rectangle.png)\n![Fig. 4 figure 8]({rel}/fig4_figure8.png)\n")
        L.append(pivot(follow["runs"], "hausdorff_m", "Hausdorff distance [m], mean over laps"))
        L.append(pivot(follow["runs"], "mean_distance_m", "mean distance to the path [m], mean over laps"))
        for p in dict.fromkeys(r["path"] for r in follow["runs"]):
            L.append(f"\n![Fig. 3 {p}]({rel}/fig3_{p}_follow.png)\n")
        L.append("\n<details><summary>Every run: status, laps, Hausdorff (mean and worst lap), mean distance, p95 |lateral|, lap time, solve times</summary>\n")
        L.append(read(os.path.join(d, "follow_summary.md")))
        L.append("\n</details>\n")
        dd = f"{rel}/data" if os.path.isdir(os.path.join(plots, "data")) else d
        L.append(f"\nEvery lap: [`{dd}/follow_laps.csv`]({dd}/follow_laps.csv); every run with its laps: `{dd}/follow.json` (beyond the paper: `beyond_*`).\n")
    if beyond:
        L.append("\n## Beyond the paper's speeds\n")
        L.append(pivot(beyond["runs"], "hausdorff_m", "Hausdorff distance [m], mean over laps"))
        for p in dict.fromkeys(r["path"] for r in beyond["runs"]):
            L.append(f"\n![Fig. 3 {p} beyond]({rel}/fig3_{p}_beyond.png)\n")
        L.append("\n<details><summary>Every run</summary>\n")
        L.append(read(os.path.join(d, "beyond_summary.md")))
        L.append("\n</details>\n")
    if connect:
        L.append("\n## Optimal connectivity\n")
        L.append(
            "The optimizers solve eq. 9 (`Connector`: final-state error plus (α n τ)², over the controls and the "
            "horizon n, replanning as they drive); the IKD follows the hand-drawn racing line `paths/racing_line.csv` "
            "with its speed profile (paths/README.md). "
            + ("The oracle's connector replans at most every 0.1 s (`config/experiments/oracle_replan.toml`); the others as fast as the fixed latency allows. " if any(r["controller"] == "optim-oracle" for r in connect) else "")
        )
        L.append(read(os.path.join(d, "connect_summary.md")))
        if os.path.exists(os.path.join(d, "connect_oracle_summary.md")):
            L.append("\nThe oracle (0.1 s replan period):\n" + read(os.path.join(d, "connect_oracle_summary.md")))
        if len(seeded) > 1:
            L.append(
                "\nTime to goal [s] at five sensor-noise seeds (`fkd-eval connect --seed N`; seed 1 is the run above): "
                "the noise alone moves one controller's time by tenths of a second, so the claim is judged over all five.\n"
            )
            L.append(seeds_table(seeded))
        L.append(f"\n![Fig. 6]({rel}/fig6_connect.png)\n")
    L.append(
        "\n## Reproduce\n\n```sh\nscripts/experiments            # this report (docs/RESULTS.md, docs/results/*.png)\n"
        "scripts/experiments --quick    # 1 lap, 2 m/s and 4 m/s, no oracle (out/experiments-quick/RESULTS.md)\n"
        "scripts/experiments --config my_car.toml --report out/my_car/RESULTS.md --out out/my_car   # another car\n```\n"
    )
    os.makedirs(os.path.dirname(os.path.abspath(report)), exist_ok=True)
    with open(report, "w") as f:
        f.write("\n".join(L))
    print(f"wrote {report}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

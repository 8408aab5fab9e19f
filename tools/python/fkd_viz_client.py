"""A Foxglove WebSocket client for fkd-viz (PyPI `websockets`; scripts/setup installs it into .venv): an
independent check of what the live view serves, and a snapshot of its scene as a PNG where no Foxglove app
can run.

It offers the subprotocols `foxglove.sdk.v1` (what the Foxglove SDK's server, and so fkd-viz, speaks) and
`foxglove.websocket.v1` (the same protocol's older name, spoken by older servers), reads the server's `serverInfo` and `advertise`
messages, subscribes to every advertised channel, and decodes the binary message frames (opcode 0x01, u32
subscription id, u64 log time, then the payload; fkd-viz's payloads are JSON). It stops when every topic of
--require has at least one message, or at --timeout.

    .venv/bin/python3 tools/python/fkd_viz_client.py --url ws://127.0.0.1:8765 \
        --require /fkd/state/pose,/fkd/path,/fkd/plan/predicted --json
    .venv/bin/python3 tools/python/fkd_viz_client.py --collect 5 --png docs/results/viz.png

--json prints one JSON object as the last line: the advertised channels (topic -> schema name, encoding),
the messages received per topic, and whether every required topic had one. The exit status is 0 when it did,
1 when not, 2 for a connection or protocol error.
"""
import argparse
import json
import struct
import sys
import time

# Offered in this order; the server picks. `foxglove.sdk.v1.1` (advertisements that reference a schema table)
# is not offered: this client reads the inline schemas of v1.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


def collect(url, require=(), timeout_s=20.0, collect_s=None, open_timeout_s=10.0):
    """Connects to `url`, subscribes to everything, returns (server_info, channels, counts, last)."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + timeout_s
    server_info, channels, counts, last = None, {}, {}, {}
    subs = {}  # subscription id -> topic
    with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=open_timeout_s, max_size=None) as ws:
        if ws.subprotocol not in SUBPROTOCOLS:
            raise RuntimeError(f"{url}: the server chose subprotocol {ws.subprotocol!r}, expected one of {SUBPROTOCOLS}")
        until = time.monotonic() + collect_s if collect_s else None
        while True:
            now = time.monotonic()
            if now >= deadline or (until is not None and now >= until):
                break
            if until is None and require and all(counts.get(t, 0) > 0 for t in require):
                break
            try:
                msg = ws.recv(timeout=min(0.5, max(0.01, deadline - now)))
            except TimeoutError:
                continue
            if isinstance(msg, str):
                m = json.loads(msg)
                op = m.get("op")
                if op == "serverInfo":
                    server_info = m
                elif op == "advertise":
                    new = []
                    for c in m["channels"]:
                        channels[c["id"]] = c
                        sid = len(subs) + 1
                        subs[sid] = c["topic"]
                        new.append({"id": sid, "channelId": c["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if not msg or msg[0] != OP_MESSAGE_DATA:
                continue
            sid, _log_time = struct.unpack_from("<IQ", msg, 1)
            topic = subs.get(sid)
            if topic is None:
                raise RuntimeError(f"message for unknown subscription {sid}")
            counts[topic] = counts.get(topic, 0) + 1
            last[topic] = json.loads(msg[13:])
        server_info = dict(server_info or {}, subprotocol=ws.subprotocol)
    return server_info, channels, counts, last


def render(last, out_png):
    """Draws the newest scene (path, trail, plan, car, ground truth) from the view's own messages."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def lines_of(topic, entity_id):
        for e in last.get(topic, {}).get("entities", []):
            if e["id"] == entity_id:
                for ln in e["lines"]:
                    yield [p["x"] for p in ln["points"]], [p["y"] for p in ln["points"]], ln["type"] == 1

    def boxes_of(entity_id):
        for e in last.get("/fkd/scene", {}).get("entities", []):
            if e["id"] == entity_id:
                for c in e["cubes"]:
                    yield c, e.get("texts", [])

    fig, ax = plt.subplots(figsize=(9, 5))
    for xs, ys, closed in lines_of("/fkd/path", "path"):
        if closed:
            xs, ys = xs + xs[:1], ys + ys[:1]
        ax.plot(xs, ys, color="0.6", lw=2, label="path (/fkd/path)")
    for xs, ys, _ in lines_of("/fkd/scene", "trail"):
        ax.plot(xs, ys, color="tab:orange", lw=1.5, label="trail")
    for xs, ys, _ in lines_of("/fkd/scene", "plan"):
        ax.plot(xs, ys, color="m", lw=2, label="plan: predicted states")
    import math

    for name, color in (("car", "tab:blue"), ("truth", "tab:green")):
        for c, texts in boxes_of(name):
            p, q, s = c["pose"]["position"], c["pose"]["orientation"], c["size"]
            yaw = 2 * math.atan2(q["z"], q["w"])
            cos, sin = math.cos(yaw), math.sin(yaw)
            corners = [(dx * s["x"] / 2, dy * s["y"] / 2) for dx, dy in ((1, 1), (1, -1), (-1, -1), (-1, 1), (1, 1))]
            xs = [p["x"] + cos * a - sin * b for a, b in corners]
            ys = [p["y"] + sin * a + cos * b for a, b in corners]
            ax.plot(xs, ys, color=color, lw=2, label="car (estimate)" if name == "car" else "car (ground truth)")
            for t in texts:
                ax.annotate(t["text"], (p["x"], p["y"]), xytext=(10, 10), textcoords="offset points")
    status = last.get("/fkd/status", {})
    mon = last.get("/fkd/monitor", {})
    hops = [f"{h['name']} p99 {h['latency_ms']['p99']:.1f} ms" for h in mon.get("hops", []) if h["count"]]
    hops = ", ".join(hops[:3]) + "\n" + ", ".join(hops[3:])
    ax.set_title(f"fkd-viz scene: {status.get('mode', '?')}, {status.get('speed_mps', 0):.2f} m/s\n{hops}",
                 fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (map)")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default="ws://127.0.0.1:8765")
    ap.add_argument("--require", default="", help="comma-separated topics that must each get a message")
    ap.add_argument("--timeout", type=float, default=20.0, help="give up after this many seconds")
    ap.add_argument("--collect", type=float, default=None, help="listen this long instead of stopping at --require")
    ap.add_argument("--png", default=None, help="draw the newest scene to this PNG")
    ap.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    a = ap.parse_args()
    require = [t for t in a.require.split(",") if t]
    try:
        info, channels, counts, last = collect(a.url, require, a.timeout, a.collect)
    except Exception as e:  # noqa: BLE001 - one line for the caller, whatever the client library raised
        print(f"fkd_viz_client: {a.url}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    ok = all(counts.get(t, 0) > 0 for t in require)
    for t in sorted(counts):
        print(f"fkd_viz_client: {t:<24} {counts[t]:>6} messages", file=sys.stderr)
    if a.png:
        render(last, a.png)
        print(f"fkd_viz_client: wrote {a.png}", file=sys.stderr)
    if a.json:
        print(json.dumps({
            "server": (info or {}).get("name"),
            "subprotocol": (info or {}).get("subprotocol"),
            "channels": {c["topic"]: {"schema": c["schemaName"], "encoding": c["encoding"]} for c in channels.values()},
            "counts": counts,
            "required_ok": ok,
            "missing": [t for t in require if counts.get(t, 0) == 0],
        }))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

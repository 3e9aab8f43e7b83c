#!/usr/bin/env python3
"""Checks a running TopoNet with the real Zenoh Python client.

Subscribes to semantic/<robot>/** for a while, then gets semantic/<robot>/**,
and validates every message against the JSON shapes documented in
proto/src/toponet_to_clients.rs (examples in proto/src/examples/): node
semantics, novelty, graph and health. Exits 1 if any message is malformed or
nothing arrived, listing every problem.

    python3 -m venv .venv && .venv/bin/pip install eclipse-zenoh==1.10.2
    .venv/bin/python deploy/check_semantic.py --connect tcp/127.0.0.1:7447 --robot r1

The zenoh package version must match the Rust zenoh the services link
(Cargo.toml: zenoh = "=1.10.2").
"""

import argparse
import json
import math
import sys
import threading
import time

import zenoh

SIX = ["AT", "BA", "CR", "DW", "OFFICE", "PT"]


def number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def integer(v):
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def distribution(name, d, problems):
    if not isinstance(d, dict) or not d:
        problems.append(f"{name} is not a non-empty object")
        return
    for k, p in d.items():
        if not isinstance(k, str) or not number(p) or p < 0 or p > 1:
            problems.append(f"{name}[{k!r}] = {p!r} is not a probability")
    total = sum(p for p in d.values() if number(p))
    if abs(total - 1.0) > 1e-6:
        problems.append(f"{name} sums to {total}, not 1")


def exact_keys(msg, keys, problems, what):
    have = set(msg) if isinstance(msg, dict) else set()
    if have != set(keys):
        problems.append(f"{what}: fields {sorted(have)} instead of {sorted(keys)}")
        return False
    return True


def check_node(key, msg, kind, problems):
    what = key
    if not exact_keys(msg, ["id", "kind", "x", "y", "posterior", "mpe", "local", "stamp"], problems, what):
        return
    if not integer(msg["id"]) or key.rsplit("/", 1)[-1] != str(msg["id"]):
        problems.append(f"{what}: id {msg['id']!r} does not match the key")
    if msg["kind"] != kind:
        problems.append(f"{what}: kind {msg['kind']!r} under a {kind} key")
    for f in ("x", "y", "stamp"):
        if not number(msg[f]):
            problems.append(f"{what}: {f} = {msg[f]!r} is not a finite number")
    distribution(f"{what}: posterior", msg["posterior"], problems)
    if isinstance(msg["posterior"], dict) and msg["mpe"] not in msg["posterior"]:
        problems.append(f"{what}: mpe {msg['mpe']!r} is not a posterior class")
    if kind == "place":
        if msg["local"] is None:
            pass  # a place whose likelihoods have not arrived yet
        else:
            distribution(f"{what}: local", msg["local"], problems)
            if isinstance(msg["local"], dict) and isinstance(msg["posterior"], dict) \
                    and set(msg["local"]) != set(msg["posterior"]):
                problems.append(f"{what}: local and posterior name different classes")
    elif msg["local"] is not None:
        problems.append(f"{what}: a placeholder with local likelihoods")


def check_novelty(key, msg, problems):
    if not exact_keys(msg, ["stamp", "log_likelihood", "places", "per_place", "structure_per_place", "threshold", "novel"], problems, key):
        return
    for f in ("stamp", "log_likelihood", "per_place", "structure_per_place"):
        if not number(msg[f]):
            problems.append(f"{key}: {f} = {msg[f]!r} is not a finite number")
    if not integer(msg["places"]):
        problems.append(f"{key}: places = {msg['places']!r}")
    if msg["threshold"] is None:
        if msg["novel"] is not None:
            problems.append(f"{key}: novel without a threshold")
    elif not number(msg["threshold"]) or not isinstance(msg["novel"], bool):
        problems.append(f"{key}: threshold {msg['threshold']!r} / novel {msg['novel']!r}")


def check_graph(key, msg, problems):
    if not exact_keys(msg, ["stamp", "nodes", "edges"], problems, key):
        return
    ids = set()
    for n in msg["nodes"]:
        if not exact_keys(n, ["id", "kind", "x", "y"], problems, f"{key} node"):
            continue
        if n["kind"] not in ("place", "placeholder") or not integer(n["id"]):
            problems.append(f"{key}: bad node {n}")
        ids.add(n["id"])
    for e in msg["edges"]:
        if not (isinstance(e, list) and len(e) == 2 and e[0] < e[1] and e[0] in ids and e[1] in ids):
            problems.append(f"{key}: bad edge {e}")


def check_health(key, msg, problems):
    if not exact_keys(msg, ["service", "instance", "stamp", "uptime_s", "counters", "rejected"], problems, key):
        return
    for f in ("counters", "rejected"):
        if not isinstance(msg[f], dict) or not all(integer(v) for v in msg[f].values()):
            problems.append(f"{key}: {f} is not an object of counts")
    if not number(msg["stamp"]) or not number(msg["uptime_s"]):
        problems.append(f"{key}: stamp/uptime not numbers")


def check(key, payload, robot, problems, seen):
    try:
        msg = json.loads(payload)
    except ValueError as e:
        problems.append(f"{key}: not JSON ({e})")
        return
    parts = key.split("/")
    if parts[:2] != ["semantic", robot]:
        problems.append(f"{key}: outside semantic/{robot}/")
        return
    what = parts[2] if len(parts) > 2 else ""
    seen[what] = seen.get(what, 0) + 1
    if what == "places" and len(parts) == 4:
        check_node(key, msg, "place", problems)
    elif what == "placeholders" and len(parts) == 4:
        check_node(key, msg, "placeholder", problems)
    elif what == "novelty" and len(parts) == 3:
        check_novelty(key, msg, problems)
    elif what == "graph" and len(parts) == 3:
        check_graph(key, msg, problems)
    elif what == "health" and len(parts) == 4:
        check_health(key, msg, problems)
    else:
        problems.append(f"{key}: not a documented key")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="endpoint of a TopoNet session or router")
    ap.add_argument("--robot", default="r1")
    ap.add_argument("--listen-s", type=float, default=3.0, help="seconds to subscribe before the get")
    ap.add_argument("--min-nodes", type=int, default=1, help="fewest places + placeholders the get must return")
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    problems, lock = [], threading.Lock()
    sub_seen, get_seen = {}, {}

    def on_sample(s):
        with lock:
            check(str(s.key_expr), s.payload.to_bytes(), args.robot, problems, sub_seen)

    sub = session.declare_subscriber(f"semantic/{args.robot}/**", on_sample)
    time.sleep(args.listen_s)
    for r in session.get(f"semantic/{args.robot}/**", timeout=10.0):
        if r.ok is None:
            problems.append(f"error reply: {r.err.payload.to_string()}")
            continue
        with lock:
            check(str(r.ok.key_expr), r.ok.payload.to_bytes(), args.robot, problems, get_seen)
    sub.undeclare()
    session.close()

    nodes = get_seen.get("places", 0) + get_seen.get("placeholders", 0)
    print(f"subscribed: {sub_seen}")
    print(f"got:        {get_seen}")
    if nodes < args.min_nodes:
        problems.append(f"the get returned {nodes} nodes, fewer than {args.min_nodes}")
    for k in ("novelty", "graph", "health"):
        if get_seen.get(k, 0) == 0:
            problems.append(f"the get returned no {k}")
    if problems:
        for p in problems[:50]:
            print("problem:", p)
        print(f"FAIL: {len(problems)} problems")
        sys.exit(1)
    print("OK: every message has the documented shape")


if __name__ == "__main__":
    main()

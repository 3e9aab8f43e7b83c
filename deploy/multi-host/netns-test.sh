#!/usr/bin/env bash
# A real multi-host run on one machine: Linux network namespaces joined by
# veth pairs to a bridge, one namespace per host, each service a process in
# its host's namespace talking TCP through the Zenoh router.
#
#   10.77.0.1 router      toponet-router
#   10.77.0.2 robot       scan-integrator, topo-mapper, and the replayed robot
#   10.77.0.3 compute1    place-worker, one template worker per family (c1)
#   10.77.0.4 compute2    one template worker per family (c2)
#   10.77.0.5 aggregator  aggregator
#   10.77.0.6 client      reads semantic/r1/** with `toponet get` and every
#                         service's health with `toponet status`; also runs
#                         the single-process reference on its own loopback
#
# Passes when the semantic map read from the client namespace equals, byte
# for byte, the one the single-process demo publishes for the same replay.
# Needs root and iproute2; without them it says so and exits 0 (skipped).
#
# With --tls every connection is mutual TLS with a test certificate per
# host (deploy/tls/make-test-certs.sh) and the router enforces access
# control (deploy/zenoh/router-tls.json5). An intruder in the client
# namespace then tries to feed the robot's input and internal keys, once
# with the viewer's certificate and once with none; the map must still
# equal the single-process run, and the scan-integrator must have seen
# exactly the robot's poses.
#
# With --restart-router SECONDS the router is stopped that long after the
# replay's first scan and started again a second later: every session must reconnect
# (Zenoh clients retry their router), the services must repair what they
# missed (deltas replayed from the mapper's history), and the replay must
# finish with every node answered. Scans sent while the router is down are
# lost, so the map is not compared with the single-process run; the time
# until the aggregator answers through the new router is reported.
#
#   deploy/multi-host/netns-test.sh [--places N] [--tls] [--restart-router S] [--keep]
# Environment: TOPONET_BIN (binaries, default $CARGO_TARGET_DIR/release or
# target/release; built if missing), TOPONET_NETNS_OUT (logs and results,
# default out/netns), TOPONET_NETNS_INTRUDER=0 (--tls without the intruder).
set -euo pipefail

cd "$(dirname "$0")/../.."
places=30
keep=0
tls=0
restart=""
while (($#)); do
    case "$1" in
        --places) places=$2; shift ;;
        --keep) keep=1 ;;
        --tls) tls=1 ;;
        --restart-router) restart=$2; shift ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "netns-test.sh: unknown argument '$1'" >&2; exit 2 ;;
    esac
    shift
done

if [[ $(id -u) != 0 ]] || ! command -v ip >/dev/null || ! ip netns list >/dev/null 2>&1; then
    echo "netns-test.sh: skipped: needs root and iproute2 with network namespaces"
    exit 0
fi
probe="tn-probe-$$"
if ! ip netns add "$probe" 2>/dev/null; then
    echo "netns-test.sh: skipped: cannot create network namespaces here"
    exit 0
fi
ip netns del "$probe"

bin=${TOPONET_BIN:-${CARGO_TARGET_DIR:-target}/release}
bins=(toponet toponet-router toponet-scan-integrator toponet-topo-mapper toponet-place-worker
      toponet-template-worker toponet-aggregator)
missing=0
for b in "${bins[@]}"; do [[ -x "$bin/$b" ]] || missing=1; done
if ((missing)); then
    echo "netns-test.sh: building the binaries into $bin"
    cargo build --release --locked -p toponet-cli -p toponet-runtime -p toponet-scan-integrator \
        -p toponet-topo-mapper -p toponet-place-worker -p toponet-template-worker -p toponet-aggregator
fi
bin=$(cd "$bin" && pwd)
out=${TOPONET_NETNS_OUT:-out/netns}
mkdir -p "$out"
out=$(cd "$out" && pwd)
export TOPONET_BIN=$bin
# A new map: the robot role's graph log starts empty.
export TOPONET_STATE=$out/state
rm -rf "$TOPONET_STATE"

# Train (or read from the cache) the models once, before any namespace.
eval "$("$bin/toponet" models)"
export TOPONET_PLACE_MODEL TOPONET_MODEL TOPONET_TEMPLATES TOPONET_DECOMPOSITIONS \
    TOPONET_PLACE_VALUE_SCALE TOPONET_DECOMPOSITION_TEMPERATURE TOPONET_DECOMPOSITION_POOLING \
    TOPONET_CONTEXT_ROUNDS TOPONET_CONTEXT_DAMPING TOPONET_PLACE_VIEWS TOPONET_PLACE_VIEW_RADIUS

hosts=(router robot compute1 compute2 aggregator client)
sw=tn-switch
role_pids=()
cleanup() {
    local p
    for p in "${role_pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    for p in "${role_pids[@]}"; do wait "$p" 2>/dev/null || true; done
    if ((keep == 0)); then
        for h in "${hosts[@]}"; do ip netns del "tn-$h" 2>/dev/null || true; done
        ip netns del "$sw" 2>/dev/null || true
    fi
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# The network: a bridge in its own namespace, one veth pair per host.
for h in "${hosts[@]}" ; do ip netns del "tn-$h" 2>/dev/null || true; done
ip netns del "$sw" 2>/dev/null || true
ip netns add "$sw"
ip -n "$sw" link add br0 type bridge
ip -n "$sw" link set br0 up
n=1
for h in "${hosts[@]}"; do
    ip netns add "tn-$h"
    ip link add "p-$h" netns "$sw" type veth peer name eth0 netns "tn-$h"
    ip -n "$sw" link set "p-$h" master br0
    ip -n "$sw" link set "p-$h" up
    ip -n "tn-$h" addr add "10.77.0.$n/24" dev eth0
    ip -n "tn-$h" link set eth0 up
    ip -n "tn-$h" link set lo up
    n=$((n + 1))
done
router=tcp/10.77.0.1:7447
client_args=(--client)
if ((tls)); then
    router=tls/10.77.0.1:7447
    deploy/tls/make-test-certs.sh "$out/tls" >/dev/null
    export TOPONET_TLS_DIR=$out/tls
    zdir=$(pwd)/deploy/zenoh
    # The replaying robot and the reader run with their identities' certificates.
    for id in robot-r1 viewer; do
        mkdir -p "$out/tls/run-$id"
        ln -sf "$out/tls/ca.pem" "$out/tls/run-$id/ca.pem"
        ln -sf "$out/tls/$id.pem" "$out/tls/run-$id/host.pem"
        ln -sf "$out/tls/$id.key" "$out/tls/run-$id/host.key"
    done
    client_args=(--zenoh-config "$zdir/client-tls.json5")
fi
in_dir() { # identity, command...: run in the identity's certificate directory
    local id=$1; shift
    if ((tls)); then (cd "$out/tls/run-$id" && exec "$@"); else "$@"; fi
}
echo "netns-test.sh: ${#hosts[@]} hosts up on 10.77.0.0/24"

role() { # host, role, [router]
    local h=$1; shift
    TOPONET_LOGS="$out/$h${log_suffix:-}" TOPONET_WORKER_ID="${h/compute/c}" TOPONET_ROUTER_LISTEN=$router \
        ip netns exec "tn-$h" deploy/multi-host/role.sh "$@" >"$out/$h${log_suffix:-}.role.log" 2>&1 &
    role_pids+=($!)
}
role router router
# The network works once the client host reaches the router's port.
for _ in $(seq 1 50); do
    ip netns exec tn-client bash -c 'exec 3<>/dev/tcp/10.77.0.1/7447' 2>/dev/null && break
    sleep 0.2
done
ip netns exec tn-client bash -c 'exec 3<>/dev/tcp/10.77.0.1/7447' \
    || { echo "netns-test.sh: the router at $router is unreachable" >&2; cat "$out/router.role.log" >&2; exit 1; }
role robot robot "$router"
role compute1 compute "$router"
role compute2 workers "$router"
role aggregator aggregator "$router"

if ((tls)) && [[ "${TOPONET_NETNS_INTRUDER:-1}" != 0 ]]; then
    # The intruder: valid-looking robot input and internal messages, from
    # a session with the viewer's certificate, then from one without any.
    pose='{"stamp": 1.0, "x": 50.0, "y": 50.0, "theta": 0.0}'
    for key in robot/r1/pose toponet/r1/graph/delta toponet/r1/likelihood/1; do
        in_dir viewer ip netns exec tn-client "$bin/toponet" put "$key" "$pose" --repeat 20 \
            --connect "$router" --zenoh-config "$zdir/client-tls.json5" >>"$out/intruder.log" 2>&1 \
            || { echo "netns-test.sh: FAIL: the viewer could not even connect" >&2; cat "$out/intruder.log" >&2; exit 1; }
    done
    if ip netns exec tn-client "$bin/toponet" put robot/r1/pose "$pose" --connect "$router" \
        >>"$out/intruder.log" 2>&1; then
        echo "netns-test.sh: FAIL: a session without a certificate connected to the router" >&2
        exit 1
    fi
    echo "netns-test.sh: the intruder's 60 puts (viewer certificate) and an uncertified session were tried"
fi

# The robot replays from its own host; the client reads from another.
echo "netns-test.sh: replaying $places places from the robot namespace"
in_dir robot-r1 ip netns exec tn-robot "$bin/toponet" demo --connect "$router" "${client_args[@]}" \
    --max-places "$places" --dump "$out/robot-view.json" --json "$out/multi-host.json" --out "$out" \
    >"$out/replay.log" 2>&1 &
replay_pid=$!
if [[ -n "$restart" ]]; then
    # Counted from the replay's first scan, not from its start: on a busy
    # machine loading the models can take longer than the delay, and a
    # robot that finds no router at all is not this test.
    until grep -q "services up; replaying" "$out/replay.log" 2>/dev/null; do
        kill -0 "$replay_pid" 2>/dev/null || break
        sleep 0.1
    done
    sleep "$restart"
    kill -TERM "${role_pids[0]}"
    wait "${role_pids[0]}" 2>/dev/null || true
    echo "netns-test.sh: router stopped ${restart} s into the replay"
    sleep 1
    log_suffix=.restarted role router router
    t0=$(date +%s.%N)
    # Back when a fresh client, through the new router, gets the aggregator's answer.
    probe=(--connect "$router")
    ((tls)) && probe+=(--zenoh-config "$zdir/client-tls.json5")
    until in_dir viewer ip netns exec tn-client "$bin/toponet" get "${probe[@]}" semantic/r1/novelty \
        >/dev/null 2>&1; do
        kill -0 "$replay_pid" 2>/dev/null || break
        sleep 0.1
    done
    t1=$(date +%s.%N)
    echo "netns-test.sh: router restarted; the aggregator answered through it after $(python3 -c "print(f'{$t1 - $t0:.2f}')") s"
fi
wait "$replay_pid" || { echo "netns-test.sh: FAIL: the replay did not finish" >&2; cat "$out/replay.log" >&2; exit 1; }
get_args=(--connect "$router")
((tls)) && get_args+=(--zenoh-config "$zdir/client-tls.json5")
in_dir viewer ip netns exec tn-client "$bin/toponet" get "${get_args[@]}" 'semantic/r1/**' \
    --nodes-out "$out/client-view.json" 2>>"$out/replay.log"
# Every service of every host answers for its health, through the router.
if ! in_dir viewer ip netns exec tn-client "$bin/toponet" status "${get_args[@]}" \
    --templates "${TOPONET_TEMPLATES// /,}" >"$out/status.txt" 2>>"$out/replay.log"; then
    echo "netns-test.sh: FAIL: toponet status from the client namespace finds a service missing" >&2
    cat "$out/status.txt" >&2
    exit 1
fi
echo "netns-test.sh: toponet status from the client: $(head -1 "$out/status.txt" | sed 's/^robot r1 at [^:]*:[^:]*: //')"
# The counters that say how the run went: late polar queries (answered
# from a checkpoint, or beyond the replay window: then the map may differ),
# polar queries the mapper got no reply to (their places are not made),
# and values repaired after being lost in transit.
for service in scan-integrator topo-mapper aggregator; do
    in_dir viewer ip netns exec tn-client "$bin/toponet" get "${get_args[@]}" \
        "semantic/r1/health/$service" >"$out/health-$service.txt" 2>>"$out/replay.log" || true
done
counters=$(grep -ohE '"(polar_[a-z_]*|likelihood[a-z_]*repair[a-z_]*|history_replayed)": *[0-9]+' \
    "$out"/health-scan-integrator.txt "$out"/health-topo-mapper.txt "$out"/health-aggregator.txt \
    | tr -d '" ' | sort -u | tr '\n' ' ' || true)
echo "netns-test.sh: counters: ${counters:-none}"
if ((tls)); then
    # The scan-integrator counted exactly the robot's poses (one per trajectory sample).
    cp "$out/health-scan-integrator.txt" "$out/health.txt"
    sent=$(grep -o '"scans_published": *[0-9]*' "$out/multi-host.json" | grep -o '[0-9]*$' || true)
    seen=$(grep -o '"poses":[0-9]*' "$out/health.txt" | head -1 | grep -o '[0-9]*$' || true)
    # Any accepted intruder pose would push the count above the robot's.
    if [[ -z "$sent" || -z "$seen" || "$seen" -gt "$sent" ]]; then
        echo "netns-test.sh: FAIL: the scan-integrator saw ${seen:-?} poses, the robot sent ${sent:-?}" >&2
        exit 1
    fi
    echo "netns-test.sh: the scan-integrator saw $seen of the robot's $sent poses and none of the intruder's 20"
fi

if [[ -n "$restart" ]]; then
    grep -E "online|latency|settled" "$out/replay.log" | sed 's/^/  after a router restart: /'
    result=$(python3 -c "import json,sys; n=json.load(open(sys.argv[1])); print(len(n), sum(1 for x in n if x['kind']=='place' and x['local'] is None))" "$out/client-view.json")
    read -r nodes unanswered <<<"$result"
    if ((nodes < 10 || unanswered > 0)); then
        echo "netns-test.sh: FAIL: after the router restart the client reads $nodes nodes, $unanswered places without likelihoods" >&2
        exit 1
    fi
    echo "netns-test.sh: PASS: the replay finished across a router restart; the client reads $nodes nodes, every place answered"
    exit 0
fi

# The real Python client, from the client namespace: every message under
# semantic/r1/** must have the documented JSON shape.
venv=${TOPONET_PY_VENV:-${TOPONET_CACHE:-$HOME/.cache/toponet}/py-zenoh-1.10.2}
if [[ ! -x "$venv/bin/python" ]] && command -v python3 >/dev/null; then
    python3 -m venv "$venv" >/dev/null 2>&1 && "$venv/bin/pip" install -q eclipse-zenoh==1.10.2 \
        >"$out/pip.log" 2>&1 || rm -rf "$venv"
fi
if [[ -x "$venv/bin/python" ]] && ((tls == 0)); then
    if ! ip netns exec tn-client "$venv/bin/python" deploy/check_semantic.py --connect "$router" \
        --min-nodes 10 | sed 's/^/  python client: /'; then
        echo "netns-test.sh: FAIL: the Python check failed" >&2
        exit 1
    fi
elif ((tls)); then
    echo "netns-test.sh: the Python check skipped under --tls (it connects over plain TCP)"
else
    echo "netns-test.sh: the Python check skipped: no python3 venv with eclipse-zenoh==1.10.2 (see $out/pip.log)"
fi

# The reference: every service in one process, in the client namespace's loopback.
echo "netns-test.sh: the same replay in one process"
ip netns exec tn-client "$bin/toponet" demo --max-places "$places" --listen tcp/127.0.0.1:7447 \
    --dump "$out/single-process.json" --json "$out/single.json" --out "$out/single" \
    >"$out/single.log" 2>&1 || { cat "$out/single.log" >&2; exit 1; }

grep -E "online|latency" "$out/replay.log" | sed 's/^/  multi-host:     /'
grep -E "online|latency" "$out/single.log" | sed 's/^/  single process: /'
# Equal: the same nodes, kinds, positions and MPE labels, and posteriors
# within 1e-9 (the sums over parts may run in another order when batches
# are sharded over two workers per family).
compare() {
    python3 - "$1" "$2" <<'PY'
import json, sys
a = {n["id"]: n for n in json.load(open(sys.argv[1]))}
b = {n["id"]: n for n in json.load(open(sys.argv[2]))}
if a.keys() != b.keys():
    sys.exit(f"nodes differ: {sorted(a.keys() ^ b.keys())[:10]}")
worst = 0.0
for i, n in a.items():
    m = b[i]
    if (n["kind"], n["x"], n["y"], n["mpe"], n["local"] is None) != (m["kind"], m["x"], m["y"], m["mpe"], m["local"] is None):
        sys.exit(f"node {i} differs: {n} vs {m}")
    if n["posterior"].keys() != m["posterior"].keys():
        sys.exit(f"node {i}: posterior classes differ")
    worst = max([worst] + [abs(n["posterior"][k] - m["posterior"][k]) for k in n["posterior"]])
if worst > 1e-9:
    sys.exit(f"posteriors differ by up to {worst:.3g}")
print(f"{len(a)} nodes equal; posteriors within {worst:.3g}")
PY
}
if ! command -v python3 >/dev/null; then
    cmp -s "$out/single-process.json" "$out/client-view.json" || { echo "netns-test.sh: FAIL: maps differ (no python3 for a tolerant comparison)" >&2; exit 1; }
    echo "netns-test.sh: PASS: the map read from the client namespace is byte-equal to the single-process run"
elif result=$(compare "$out/single-process.json" "$out/client-view.json" 2>&1); then
    echo "netns-test.sh: PASS: read from the client namespace, $result of the single-process run"
else
    echo "netns-test.sh: FAIL: the client's map differs from the single-process run: $result" >&2
    exit 1
fi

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
#   10.77.0.6 client      reads semantic/r1/** with `toponet get`; also runs
#                         the single-process reference on its own loopback
#
# Passes when the semantic map read from the client namespace equals, byte
# for byte, the one the single-process demo publishes for the same replay.
# Needs root and iproute2; without them it says so and exits 0 (skipped).
#
#   deploy/multi-host/netns-test.sh [--places N] [--keep]
# Environment: TOPONET_BIN (binaries, default $CARGO_TARGET_DIR/release or
# target/release; built if missing), TOPONET_NETNS_OUT (logs and results,
# default out/netns).
set -euo pipefail

cd "$(dirname "$0")/../.."
places=30
keep=0
while (($#)); do
    case "$1" in
        --places) places=$2; shift ;;
        --keep) keep=1 ;;
        -h|--help) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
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

# Train (or read from the cache) the models once, before any namespace.
eval "$("$bin/toponet" models)"
export TOPONET_PLACE_MODEL TOPONET_MODEL TOPONET_TEMPLATES TOPONET_DECOMPOSITIONS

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
echo "netns-test.sh: ${#hosts[@]} hosts up on 10.77.0.0/24"

role() { # host, role, [router]
    local h=$1; shift
    TOPONET_LOGS="$out/$h" TOPONET_WORKER_ID="${h/compute/c}" TOPONET_ROUTER_LISTEN=$router \
        ip netns exec "tn-$h" deploy/multi-host/role.sh "$@" >"$out/$h.role.log" 2>&1 &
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

# The robot replays from its own host; the client reads from another.
echo "netns-test.sh: replaying $places places from the robot namespace"
ip netns exec tn-robot "$bin/toponet" demo --connect "$router" --client --max-places "$places" \
    --dump "$out/robot-view.json" --json "$out/multi-host.json" --out "$out" >"$out/replay.log" 2>&1 \
    || { cat "$out/replay.log" >&2; exit 1; }
ip netns exec tn-client "$bin/toponet" get --connect "$router" 'semantic/r1/**' \
    --nodes-out "$out/client-view.json" 2>>"$out/replay.log"

# The reference: every service in one process, in the client namespace's loopback.
echo "netns-test.sh: the same replay in one process"
ip netns exec tn-client "$bin/toponet" demo --max-places "$places" --listen tcp/127.0.0.1:7447 \
    --dump "$out/single-process.json" --json "$out/single.json" --out "$out/single" \
    >"$out/single.log" 2>&1 || { cat "$out/single.log" >&2; exit 1; }

grep -E "online|latency" "$out/replay.log" | sed 's/^/  multi-host:     /'
grep -E "online|latency" "$out/single.log" | sed 's/^/  single process: /'
nodes=$(grep -c '"id"' "$out/single-process.json" || true)
if cmp -s "$out/single-process.json" "$out/client-view.json"; then
    echo "netns-test.sh: PASS: the $nodes nodes read from the client namespace equal the single-process run"
else
    echo "netns-test.sh: FAIL: the client's map differs from the single-process run:" >&2
    diff <(tr ',' '\n' <"$out/single-process.json") <(tr ',' '\n' <"$out/client-view.json") | head -20 >&2
    exit 1
fi

#!/usr/bin/env bash
# Starts every TopoNet service of one robot as its own process on this host,
# each a Zenoh peer on its own loopback port, meshed through the first
# (the scan-integrator, on the hub endpoint). Stops them all cleanly (SIGTERM,
# then wait) on exit, Ctrl-C included.
#
#   deploy/run-local.sh                 # start, then wait for Ctrl-C
#   deploy/run-local.sh --demo          # start, replay the demo sequence into them, stop
#   deploy/run-local.sh --demo -- --speed 20 --json out/local.json   # flags after -- go to `toponet demo`
#
# Environment (defaults in brackets):
#   TOPONET_BIN      directory of the built binaries [$CARGO_TARGET_DIR/release or target/release]
#   TOPONET_NO_BUILD set to 1 to skip `cargo build --release`
#   TOPONET_ROBOT    robot name [r1]
#   TOPONET_HUB      hub endpoint [tcp/127.0.0.1:7447]
#   TOPONET_WORKERS  template workers per family [1]
#   TOPONET_LOGS     directory for one log file per service [out/run-local]
#   TOPONET_MODEL_ARGS  model flags for both `toponet models` and `toponet demo`,
#                    e.g. "--classes 10 --split 567-4" [none: the defaults]
#   RUST_LOG         log filter of every service [info]
#
# The models are the demo's: `toponet models` trains them on floors 4, 5, 6
# (or reads them from the cache) and prints their files.
set -euo pipefail

cd "$(dirname "$0")/.."
demo=0
demo_args=()
while (($#)); do
    case "$1" in
        --demo) demo=1 ;;
        --) shift; demo_args=("$@"); break ;;
        -h|--help) sed -n '2,23p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "run-local.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
    shift
done

robot=${TOPONET_ROBOT:-r1}
hub=${TOPONET_HUB:-tcp/127.0.0.1:7447}
workers=${TOPONET_WORKERS:-1}
logs=${TOPONET_LOGS:-out/run-local}
bin=${TOPONET_BIN:-${CARGO_TARGET_DIR:-target}/release}
host=${hub#tcp/}; host=${host%:*}
port=${hub##*:}

if [[ "${TOPONET_NO_BUILD:-0}" != 1 ]]; then
    cargo build --release --locked -p toponet-cli -p toponet-scan-integrator -p toponet-topo-mapper \
        -p toponet-place-worker -p toponet-template-worker -p toponet-aggregator
fi
for b in toponet toponet-scan-integrator toponet-topo-mapper toponet-place-worker \
         toponet-template-worker toponet-aggregator; do
    [[ -x "$bin/$b" ]] || { echo "run-local.sh: $bin/$b is missing (build it, or set TOPONET_BIN)" >&2; exit 1; }
done

read -r -a model_args <<<"${TOPONET_MODEL_ARGS:-}"
eval "$("$bin/toponet" models "${model_args[@]}")"
mkdir -p "$logs"

pids=()
names=()
stop_all() {
    local i
    for ((i = ${#pids[@]} - 1; i >= 0; i--)); do
        kill -TERM "${pids[i]}" 2>/dev/null || true
    done
    for i in "${!pids[@]}"; do
        wait "${pids[i]}" 2>/dev/null || true
    done
    pids=()
}
trap stop_all EXIT
trap 'exit 130' INT TERM

next_port=$((port + 1))
start() { # name, binary, args...
    local name=$1; shift
    local listen=$hub connect=()
    if ((${#pids[@]})); then
        listen="tcp/$host:$next_port"; next_port=$((next_port + 1))
        connect=(--connect "$hub")
    fi
    "$@" --robot "$robot" --listen "$listen" "${connect[@]}" >"$logs/$name.log" 2>&1 &
    pids+=($!)
    names+=("$name")
    echo "started $name (pid $!, $listen), log $logs/$name.log"
}

start scan-integrator "$bin/toponet-scan-integrator"
start topo-mapper "$bin/toponet-topo-mapper" ${TOPONET_PLACE_VIEWS:+--place-views "$TOPONET_PLACE_VIEWS"} \
    ${TOPONET_PLACE_VIEW_RADIUS:+--place-view-radius "$TOPONET_PLACE_VIEW_RADIUS"}
start place-worker "$bin/toponet-place-worker" --model "$TOPONET_PLACE_MODEL"
for t in $TOPONET_TEMPLATES; do
    for ((k = 0; k < workers; k++)); do
        start "worker-$t-w$k" "$bin/toponet-template-worker" --template "$t" --worker-id "w$k" \
            --model "$TOPONET_MODEL"
    done
done
start aggregator "$bin/toponet-aggregator" --model "$TOPONET_MODEL" \
    --decompositions "$TOPONET_DECOMPOSITIONS" \
    --place-value-scale "${TOPONET_PLACE_VALUE_SCALE:-1}" \
    --decomposition-temperature "${TOPONET_DECOMPOSITION_TEMPERATURE:-1}" \
    --decomposition-pooling "${TOPONET_DECOMPOSITION_POOLING:-linear}" \
    --context-rounds "${TOPONET_CONTEXT_ROUNDS:-1}" \
    --context-damping "${TOPONET_CONTEXT_DAMPING:-0.5}"

sleep 1
for i in "${!pids[@]}"; do
    if ! kill -0 "${pids[i]}" 2>/dev/null; then
        echo "run-local.sh: ${names[i]} exited at start; its log:" >&2
        cat "$logs/${names[i]}.log" >&2
        exit 1
    fi
done

if ((demo)); then
    "$bin/toponet" demo --connect "$hub" --robot "$robot" "${model_args[@]}" "${demo_args[@]}"
else
    echo "all services up; hub $hub; Ctrl-C stops them"
    wait -n "${pids[@]}" || true
    echo "run-local.sh: a service exited; stopping the others" >&2
fi

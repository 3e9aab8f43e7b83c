#!/usr/bin/env bash
# Runs one role of a multi-host TopoNet deployment on this host, in the
# foreground, until SIGTERM or Ctrl-C (then stops its services cleanly).
#
#   role.sh router                      # the Zenoh router (toponet-router)
#   role.sh robot      ROUTER_ENDPOINT  # scan-integrator + topo-mapper, next to the laser
#   role.sh compute    ROUTER_ENDPOINT  # place-worker + one template worker per family
#   role.sh workers    ROUTER_ENDPOINT  # one template worker per family only
#   role.sh aggregator ROUTER_ENDPOINT  # the aggregator (publishes semantic/<robot>/**)
#
# ROUTER_ENDPOINT is e.g. tcp/10.0.0.1:7447. Environment (defaults in brackets):
#   TOPONET_BIN          directory of the binaries [/usr/local/bin if toponet is there, else target/release]
#   TOPONET_ROBOT        robot name [r1]
#   TOPONET_WORKER_ID    worker id suffix of this host's template workers [hostname]
#   TOPONET_PLACE_MODEL, TOPONET_MODEL, TOPONET_TEMPLATES, TOPONET_DECOMPOSITIONS,
#   TOPONET_PLACE_VALUE_SCALE, TOPONET_DECOMPOSITION_TEMPERATURE,
#   TOPONET_DECOMPOSITION_POOLING, TOPONET_CONTEXT_ROUNDS, TOPONET_CONTEXT_DAMPING,
#   TOPONET_PLACE_VIEWS, TOPONET_PLACE_VIEW_RADIUS
#                        the model files and settings; default: what `toponet models` prints
#   TOPONET_ZENOH_DIR    directory of router.json5 and client.json5 [deploy/zenoh]
#   TOPONET_ROUTER_LISTEN  the router's listen endpoint [from router.json5]
#   TOPONET_LOGS         where each service logs [stderr of this script]
#   TOPONET_STATE        where the robot role keeps the topo-mapper's graph log,
#                        <state>/<robot>/graph.log, replayed when the mapper
#                        starts again [${XDG_STATE_HOME:-~/.local/state}/toponet];
#                        remove the file to begin a new map
#   TOPONET_TLS_DIR      a directory with ca.pem and <identity>.pem/.key (see
#                        deploy/tls/make-test-certs.sh): run over mutual TLS
#                        with access control (router-tls.json5, client-tls.json5);
#                        the router endpoint is then tls/HOST:7447. Identities:
#                        router, robot-<robot>, compute, aggregator.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
role=${1:-}
router=${2:-}
case "$role" in
    -h|--help|"") sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; [[ -n "$role" ]]; exit ;;
    router|robot|compute|workers|aggregator) ;;
    *) echo "role.sh: unknown role '$role' (router, robot, compute, workers, aggregator)" >&2; exit 2 ;;
esac
if [[ "$role" != router && -z "$router" ]]; then
    echo "role.sh: role $role needs the router's endpoint, e.g. tcp/10.0.0.1:7447" >&2
    exit 2
fi

if [[ -z "${TOPONET_BIN:-}" ]]; then
    if [[ -x /usr/local/bin/toponet ]]; then TOPONET_BIN=/usr/local/bin
    else TOPONET_BIN="${CARGO_TARGET_DIR:-$here/../../target}/release"; fi
fi
bin=$(cd "$TOPONET_BIN" && pwd)
zdir=$(cd "${TOPONET_ZENOH_DIR:-$here/../zenoh}" && pwd)
robot=${TOPONET_ROBOT:-r1}
wid=${TOPONET_WORKER_ID:-$(hostname)}

pids=()
stop_all() {
    local p
    for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
    pids=()
}
trap stop_all EXIT
trap 'exit 130' INT TERM

# With TLS, each identity runs in a directory holding ca.pem and its own
# certificate as host.pem/host.key (the names client-tls.json5 uses).
tls=${TOPONET_TLS_DIR:-}
client_cfg=$zdir/client.json5
router_cfg=$zdir/router.json5
if [[ -n "$tls" ]]; then
    tls=$(cd "$tls" && pwd)
    client_cfg=$zdir/client-tls.json5
    router_cfg=$zdir/router-tls.json5
fi
identity_dir() { # identity -> a directory to run in
    local id=$1 d
    [[ -z "$tls" ]] && { pwd; return; }
    [[ "$id" == router ]] && { echo "$tls"; return; }
    d=$tls/run-$id
    mkdir -p "$d"
    ln -sf "$tls/ca.pem" "$d/ca.pem"
    ln -sf "$tls/$id.pem" "$d/host.pem"
    ln -sf "$tls/$id.key" "$d/host.key"
    echo "$d"
}
case "$role" in
    router) identity=router ;;
    robot) identity="robot-$robot" ;;
    compute|workers) identity=compute ;;
    aggregator) identity=aggregator ;;
esac
rundir=$(identity_dir "$identity")
if [[ -n "${TOPONET_LOGS:-}" ]]; then
    mkdir -p "$TOPONET_LOGS"
    TOPONET_LOGS=$(cd "$TOPONET_LOGS" && pwd)
fi

run() { # name, command...
    local name=$1; shift
    if [[ -n "${TOPONET_LOGS:-}" ]]; then
        (cd "$rundir" && exec "$@") >"$TOPONET_LOGS/$name.log" 2>&1 &
    else
        (cd "$rundir" && exec "$@") &
    fi
    pids+=($!)
    echo "role $role: started $name (pid $!)" >&2
}

service() { # name, binary, args...: a client of the router
    local name=$1 b=$2; shift 2
    run "$name" "$bin/$b" --zenoh-config "$client_cfg" --connect "$router" --robot "$robot" "$@"
}

models() {
    if [[ -z "${TOPONET_MODEL:-}" || -z "${TOPONET_PLACE_MODEL:-}" ]]; then
        eval "$("$bin/toponet" models)"
    fi
}

case "$role" in
    router)
        listen=()
        [[ -n "${TOPONET_ROUTER_LISTEN:-}" ]] && listen=(--listen "$TOPONET_ROUTER_LISTEN")
        run router "$bin/toponet-router" --zenoh-config "$router_cfg" "${listen[@]}"
        ;;
    robot)
        service scan-integrator toponet-scan-integrator
        state=${TOPONET_STATE:-${XDG_STATE_HOME:-$HOME/.local/state}/toponet}
        service topo-mapper toponet-topo-mapper --graph-log "$state/$robot/graph.log" \
            ${TOPONET_PLACE_VIEWS:+--place-views "$TOPONET_PLACE_VIEWS"} \
            ${TOPONET_PLACE_VIEW_RADIUS:+--place-view-radius "$TOPONET_PLACE_VIEW_RADIUS"}
        ;;
    compute|workers)
        models
        [[ "$role" == compute ]] && service place-worker toponet-place-worker --model "$TOPONET_PLACE_MODEL"
        for t in $TOPONET_TEMPLATES; do
            service "worker-$t" toponet-template-worker --template "$t" --worker-id "$wid" \
                --model "$TOPONET_MODEL"
        done
        ;;
    aggregator)
        models
        service aggregator toponet-aggregator --model "$TOPONET_MODEL" \
            --decompositions "$TOPONET_DECOMPOSITIONS" \
            --place-value-scale "${TOPONET_PLACE_VALUE_SCALE:-1}" \
            --decomposition-temperature "${TOPONET_DECOMPOSITION_TEMPERATURE:-1}" \
            --decomposition-pooling "${TOPONET_DECOMPOSITION_POOLING:-linear}" \
            --context-rounds "${TOPONET_CONTEXT_ROUNDS:-1}" \
            --context-damping "${TOPONET_CONTEXT_DAMPING:-0.5}"
        ;;
esac

wait -n "${pids[@]}" || true
echo "role $role: a service exited; stopping the others" >&2
exit 1

#!/usr/bin/env bash
# Runs the fuzz targets one at a time, each for SECONDS, single worker.
#
#   fuzz/run.sh SECONDS [TARGET...]     (default: every target)
#
# Each target starts from its seeds (fuzz/seeds/<target>/, read-only) and
# its working corpus (fuzz/corpus/<target>/, grown by the run); crashes go
# to fuzz/artifacts/<target>/, full logs to fuzz/logs/<target>.log. One
# summary line per target (seconds, executions, crashes) is printed and
# written to fuzz/last-run.txt as each target finishes.
#
# Environment: FUZZ_BUILD_JOBS (cargo build jobs, default 1),
# FUZZ_EXTRA_ARGS (extra libFuzzer flags).
set -euo pipefail

usage() { echo "usage: $0 SECONDS [TARGET...]" >&2; exit 2; }
[[ $# -ge 1 && $1 =~ ^[0-9]+$ ]] || usage
secs=$1
shift

fuzz_dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
cd "$fuzz_dir"

if [[ $# -gt 0 ]]; then
    targets=("$@")
else
    mapfile -t targets < <(cargo +nightly fuzz list)
fi

# Single cargo job throughout (also for a rebuild `cargo fuzz run` may do).
export CARGO_BUILD_JOBS=${FUZZ_BUILD_JOBS:-1}

# Build every requested target first (debug assertions on: an overflow is a panic).
for t in "${targets[@]}"; do
    [[ -f fuzz_targets/$t.rs ]] || { echo "no such target: $t" >&2; exit 2; }
done
# `cargo fuzz build` takes one target name or none (all).
if [[ ${#targets[@]} -eq 1 ]]; then
    cargo +nightly fuzz build -a "${targets[0]}"
else
    cargo +nightly fuzz build -a
fi

summary=last-run.txt
mkdir -p logs
{
    echo "# fuzz/run.sh $secs $* -- started $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(hostname)"
    echo "# $(cargo +nightly --version); toponet-proto @ $(git -C .. rev-parse --short HEAD 2>/dev/null || echo '?')$(git -C .. diff --quiet -- proto 2>/dev/null || echo ' (+local proto changes)')"
    printf '%-18s %8s %12s %8s %s\n' target seconds executions crashes status
} | tee "$summary"

total_crashes=0
for t in "${targets[@]}"; do
    mkdir -p "corpus/$t" "artifacts/$t" "seeds/$t"
    before=$(find "artifacts/$t" -type f | wc -l)
    log=logs/$t.log
    start=$(date +%s)
    set +e
    # shellcheck disable=SC2086
    cargo +nightly fuzz run -a "$t" "corpus/$t" "seeds/$t" -- \
        -max_total_time="$secs" -rss_limit_mb=2048 -print_final_stats=1 \
        -artifact_prefix="artifacts/$t/" ${FUZZ_EXTRA_ARGS:-} >"$log" 2>&1
    rc=$?
    set -e
    elapsed=$(( $(date +%s) - start ))
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | tail -n 1 | grep -o '[0-9]*$' || true)
    after=$(find "artifacts/$t" -type f | wc -l)
    crashes=$(( after - before ))
    total_crashes=$(( total_crashes + crashes ))
    if [[ $rc -eq 0 ]]; then status=ok; else status="exit $rc (see fuzz/$log)"; fi
    printf '%-18s %8s %12s %8s %s\n' "$t" "$elapsed" "${execs:-?}" "$crashes" "$status" | tee -a "$summary"
done
echo "# finished $(date -u +%Y-%m-%dT%H:%M:%SZ); crashes: $total_crashes" | tee -a "$summary"
[[ $total_crashes -eq 0 ]]

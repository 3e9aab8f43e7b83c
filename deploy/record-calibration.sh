#!/usr/bin/env bash
# Records the online replays that `toponet demo --calibrate-on DIR` (and
# `toponet models` / `toponet load` with it) choose the aggregator's knobs
# on: for each calibration fold of a split (each of its last two training
# floors held out in turn, the models trained on the others), every
# sequence of the held-out floor replayed through fresh services.
#
#   deploy/record-calibration.sh DIR                      # split 456-7, 6 classes
#   deploy/record-calibration.sh DIR --split 567-4 --classes 10
#   toponet demo --calibrate-on DIR --sequence all        # then use it
#
# Flags after DIR go to every `toponet demo` it runs (model flags must be
# the ones the calibrated demo will use: they pick the fold models).
# Each fold takes about 5 minutes (8 replays at 10x walking speed).
#
# Environment: TOPONET_BIN, the directory of the built `toponet`
# [$CARGO_TARGET_DIR/release or target/release]; TOPONET_NO_BUILD=1 skips
# `cargo build --release -p toponet-cli`.
set -euo pipefail

cd "$(dirname "$0")/.."
case "${1:-}" in
    ""|-h|--help) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
esac
dir=$1; shift
split=456-7
args=()
while (($#)); do
    case "$1" in
        --split) split=$2; shift 2 ;;
        --split=*) split=${1#--split=}; shift ;;
        *) args+=("$1"); shift ;;
    esac
done
train=${split%-*}
if [[ ! "$split" =~ ^[0-9]+-[0-9]+$ || ${#train} -lt 2 ]]; then
    echo "record-calibration.sh: --split '$split' needs two or more training floors, e.g. 456-7" >&2
    exit 2
fi

bin=${TOPONET_BIN:-${CARGO_TARGET_DIR:-target}/release}
if [[ "${TOPONET_NO_BUILD:-0}" != 1 ]]; then
    cargo build --release -p toponet-cli
fi

# The folds `toponet demo --calibrate` holds out: the last two training floors.
folds=("${train: -1}")
if ((${#train} >= 2)); then folds+=("${train: -2:1}"); fi
for held in "${folds[@]}"; do
    inner=${train//$held/}
    echo "fold $inner-$held: replaying every sequence of floor $held" >&2
    mkdir -p "$dir/$held"
    "$bin/toponet" demo --split "$inner-$held" --sequence all "${args[@]}" \
        --json "$dir/$held.json" --dump "$dir/$held/dump" --graph "$dir/$held/graph" \
        --out "$dir/$held/png"
done
echo "recorded in $dir: run toponet demo --calibrate-on $dir --split $split ${args[*]}" >&2

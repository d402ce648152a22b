#!/usr/bin/env bash
# Fuzzes every parser and entry point for SECONDS each (default 600), the runtime's targets and
# the exporter's GraspNet readers. Needs the nightly toolchain; installs cargo-fuzz if missing.
#   runtime/fuzz/run.sh [SECONDS] [TARGET...]      e.g. runtime/fuzz/run.sh 60 ply npy
# New corpus entries stay in {runtime,exporter}/fuzz/corpus (only seed-* files are tracked).
# Every crash, leak, timeout or out-of-memory input is copied to .../fuzz/regressions/<target>/,
# which the default test suite replays (`fuzz_regressions` in each crate's integration tests):
# commit it with the fix. A summary line per target goes to fuzz/summary.txt.
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
secs="${1:-600}"
shift || true
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
runtime_targets="model_file ply npy png ipc_frame detect_cloud"
exporter_targets="npz npy mat xml"
want=" ${*:-} "
summary="$here/summary.txt"
: > "$summary"
run() { # crate-dir target sanitizer
    local dir="$1" t="$2" san="$3"
    [ "$want" = "  " ] || [[ "$want" == *" $t "* ]] || return 0
    mkdir -p "$dir/corpus/$t" "$dir/regressions/$t"
    echo "== $(basename "$(dirname "$dir")")/$t: $secs s"
    (cd "$dir" && cargo +nightly fuzz run --sanitizer "$san" "$t" "corpus/$t" -- \
        -max_total_time="$secs" -rss_limit_mb=4096 -max_len=65536 -timeout=20 \
        > "log-$t.txt" 2>&1)
    local rc=$?
    for f in "$dir"/artifacts/"$t"/{crash,leak,timeout,oom}-*; do
        [ -e "$f" ] && cp "$f" "$dir/regressions/$t/" && echo "   found: $f"
    done
    local line
    line=$(grep -E "^#[0-9]+.*(DONE|pulse)" "$dir/log-$t.txt" | tail -1)
    echo "$(basename "$(dirname "$dir")")/$t rc=$rc ${secs}s $line" | tee -a "$summary"
}
# The runtime has unsafe SIMD code: AddressSanitizer. The exporter's readers are safe Rust
# (panics are what to find): no sanitizer, which also builds candle much faster.
for t in $runtime_targets; do run "$here" "$t" address; done
for t in $exporter_targets; do run "$here/../../exporter/fuzz" "$t" none; done

#!/usr/bin/env bash
# Runs every cargo-fuzz target for a while and prints, per target, the executions, the corpus
# it grew and what it found. A benchmark, not a test: CI runs the crash regressions (the unit
# tests named in fuzz/README.md), not this.
#
#   benches/fuzz.sh [SECONDS_PER_TARGET=600] [PARALLEL=2] [TARGET ...]
#
# Needs the nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`). The first build of
# the app targets (scan_store, rig_toml) compiles burn instrumented: 71 min here on two busy
# cores. Findings land in fuzz/artifacts/TARGET/; the grown corpus in fuzz/corpus/TARGET/
# (both ignored by git).
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
seconds=${1:-600}
parallel=${2:-2}
shift $(( $# > 2 ? 2 : $# ))
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    targets=(frame_decoder mat mesh image diligent_text calibration_toml scan_store rig_toml)
fi
# Safe Rust: the findings are panics, overflows (checked in this build), hangs and memory
# blow-ups, which need no address sanitizer; without it each execution is several times faster.
build_flags=(--sanitizer none --debug-assertions)
# The app targets need the `app` feature (and its long build); the format targets do not.
if printf '%s\n' "${targets[@]}" | grep -qx 'scan_store\|rig_toml'; then
    # Its own target folder, so a run of the format targets alone does not rebuild theirs.
    build_flags+=(--features app --target-dir target-app)
fi
for target in "${targets[@]}"; do
    cargo +nightly fuzz build "${build_flags[@]}" "$target"
done
mkdir -p logs
run_one() {
    local target=$1
    mkdir -p "corpus/$target" "seeds/$target"
    # -rss_limit_mb: an input that makes a reader allocate past 2 GB is a finding;
    # -timeout: so is one that takes more than 10 s.
    cargo +nightly fuzz run "${build_flags[@]}" "$target" "corpus/$target" "seeds/$target" -- \
        -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10 -print_final_stats=1 \
        > "logs/$target.log" 2>&1 || true
    local executions corpus crashes
    executions=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "logs/$target.log" | grep -o '[0-9]*$' || echo "?")
    corpus=$(find "corpus/$target" -type f | wc -l)
    crashes=$(find "artifacts/$target" -type f 2>/dev/null | wc -l)
    printf '%-18s %6ss  %12s executions  %6s corpus files  %3s findings\n' \
        "$target" "$seconds" "$executions" "$corpus" "$crashes"
}
export -f run_one
export seconds
export build_flags_text="${build_flags[*]}"
printf '%s\n' "${targets[@]}" | xargs -P "$parallel" -I{} bash -c 'build_flags=($build_flags_text); run_one {}'

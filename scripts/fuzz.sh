#!/usr/bin/env bash
# Fuzz the parsers: each target for SECONDS (default 600) from the committed
# seeds (fuzz/seeds/) plus the corpus earlier runs grew (fuzz/corpus/, not
# committed). Needs the nightly toolchain and cargo-fuzz (`cargo install
# cargo-fuzz`). Findings land in fuzz/artifacts/<target>/; logs in
# fuzz/logs/. Usage: scripts/fuzz.sh [SECONDS] [TARGET…]
set -uo pipefail
secs=${1:-600}
shift || true
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(pipeline_yaml geojson valhalla_responses)
cd "$(dirname "$0")/../fuzz"
export CARGO_TARGET_DIR=${BEV_BATCH_HOME:-$HOME/.cache/bev-batch}/fuzz-target
mkdir -p logs
status=0
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t"
  # --dev: overflow checks on, and a build of minutes rather than the
  # release profile's far longer one. -s none: safe Rust; the fuzzer looks
  # for panics, hangs and runaway memory, which need no sanitizer.
  cargo +nightly fuzz run --dev -s none "$t" "corpus/$t" "seeds/$t" -- \
    -max_total_time="$secs" -rss_limit_mb=4096 -timeout=10 -print_final_stats=1 \
    >"logs/$t.log" 2>&1 || status=1
  echo "== $t: $(grep -E '^stat::number_of_executed_units' "logs/$t.log" | tail -1) \
$(grep -cE 'panicked|ERROR: libFuzzer|deadly signal' "logs/$t.log") finding line(s); corpus $(ls "corpus/$t" | wc -l) inputs"
done
exit $status

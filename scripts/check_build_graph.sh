#!/usr/bin/env bash
# `just demo` builds the binaries (normal dependencies); `just test` adds the
# dev-dependencies. Cargo unifies features per build, so a dev-dependency that
# turns on a feature of a crate the binaries share (tempfile turning on
# rustix/fs) gives that crate, and everything above it, a second build. This
# lists every crate whose features differ between the two graphs and exits 1
# if there is one; the fix is to ask for the same features in Cargo.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
graph() { cargo tree --workspace --locked -e "$1" -f '{p} [{f}]' --prefix none | sed 's/ (\*)$//' | sort -u; }
normal=$(graph normal,build)
all=$(graph normal,build,dev)
# Crates of the normal graph whose line (name, version, features) the test
# graph does not have: the test build would compile them a second time.
differ=$(comm -23 <(echo "$normal") <(echo "$all"))
if [ -n "$differ" ]; then
  echo "build graph: these crates get other features in \`just test\` than in \`just demo\` (and are built twice):" >&2
  while read -r line; do
    name=${line%% *}
    echo "  demo: $line" >&2
    echo "$all" | awk -v n="$name" '$1 == n { print "  test: " $0 }' >&2
  done <<<"$differ"
  exit 1
fi
echo "build graph: the $(echo "$normal" | wc -l) crates of \`just demo\` have the same features in \`just test\` (only $(( $(echo "$all" | wc -l) - $(echo "$normal" | wc -l) )) test-only crates are added)"

#!/usr/bin/env bash
# The shipped models on the held-out test trips, at the top of REPORT.
#
#   scripts/eval_report.sh BIN REPORT
#
# `bev-batch evaluate` on every test trip (pieces of split trips included)
# replaces what comes before REPORT's first `## ` heading; the same on the
# trips `ingest` kept whole is its "Whole test trips only" section. The other
# sections (ablation, leave one persona out, second region, …) are kept.
set -euo pipefail
bin=$1 report=$2
mkdir -p out
"$bin" evaluate pipelines/drivers_helsinki.yaml --data data/drivers/dataset --generic models/generic.onnx \
  --out out/driver_eval_test.md >/dev/null
python3 scripts/report_section.py --head "$report" <out/driver_eval_test.md
"$bin" evaluate pipelines/drivers_helsinki.yaml --data data/drivers/dataset --generic models/generic.onnx \
  --whole-trips --out out/driver_eval_whole.md >/dev/null
{
  echo "## Whole test trips only"
  echo
  echo "The same evaluation on the test trips \`ingest\` kept whole (\`--whole-trips\`): a split trip's pieces"
  echo "start and end moving, where every profile but the true one starts from and brakes to a standstill,"
  echo "which biases the PID's and the drawn stops' energy up on pieces."
  echo
  cat out/driver_eval_whole.md
} | python3 scripts/report_section.py "$report"

#!/usr/bin/env bash
# How many trips does a new driver need before a model fine-tuned from the
# generic one beats the generic model on that driver's held-out test trips?
#
#   scripts/few_trips.sh BIN REPORT "DRIVER…" "N1 N2 …" [train flags…]
#
# For each DRIVER and N: `bev-batch train --init models/generic.onnx
# --drivers DRIVER --max-train-trips N`, then `bev-batch evaluate
# --whole-trips` on DRIVER's test split, beside the shipped model
# (models/sumo_DRIVER.onnx, trained on all its training trips). Writes (or
# replaces) REPORT's "How many trips beat the generic model" section: one
# Markdown table per driver (speed MAE/RMSE and Wh/km error of the
# fine-tuned model next to the generic model's). Models and logs go to
# out/few_trips/.
set -euo pipefail
bin=$1 report=$2 drivers=$3 counts=$4
shift 4
out=out/few_trips
mkdir -p "$out"
# Columns of evaluate's table: 5 MAE, 6 RMSE, 8 Wh/km vs true.
cols() { grep -m1 "^| $1 | $2 |" "$3" | awk -F'|' '{gsub(/ /, "", $5); gsub(/ /, "", $6); gsub(/^ +| +$/, "", $8); print $5 " | " $6 " | " $8}'; }
trips() { grep -m1 "^| $1 | personalized |" "$2" | awk -F'|' '{gsub(/ /, "", $4); print $4}'; }
# The band table's row of DRIVER's personalized profile: the route error
# drawn, and the share of the trips inside P10–P90 from the drives alone and
# with it (below / inside / above).
band() {
  awk -F'|' -v d="$1" '/^\| driver \| profile \| trips \| route error \|/ { on = 1 }
    on && $2 == " " d " " && $3 == " personalized " { gsub(/^ +| +$/, "", $5); gsub(/^ +| +$/, "", $6); gsub(/^ +| +$/, "", $7); print $5 " | " $6 " | " $7; exit }' "$2"
}
section="## How many trips beat the generic model

Made by \`scripts/few_trips.sh\` (\`just few-trips\`; not part of \`just train\`): fine-tuned from \`generic.onnx\`
on the first N training trips of one persona (\`$*\`, to early stopping), evaluated on its whole test
trips (\`--whole-trips\`) beside the shipped model, trained on all of them. Wh/km against the true trace in
its recorded time (the drawn stops' standing included). The band: the share of those trips inside the
P10–P90 of the model's drawn drives alone and with the route error drawn (below / inside / above; 10 / 80 /
10 % if it held). No \`route-error\` is run on the fine-tuned models, as a driver with this few trips
could not: each draws the route error of the model it was fine-tuned from (\`bev_batch.route_error_prior\`,
the generic model's), the shipped ones their own."
# The shipped models, once for every driver.
shipped="$out/eval_shipped.md"
"$bin" evaluate pipelines/drivers_helsinki.yaml --data data/drivers/dataset --generic models/generic.onnx \
  --whole-trips --out "$shipped" >"$out/eval_shipped.log" 2>&1
for d in $drivers; do
  rows=""
  for n in $counts; do
    m="$out/${d}_$n.onnx"
    "$bin" train --data data/drivers/dataset --drivers "$d" --init models/generic.onnx --out "$m" \
      --driver-id "$d" --max-train-trips "$n" --quiet --checkpoint-dir "$out/${d}_$n.ckpt" "$@" >"$out/train_${d}_$n.log" 2>&1
    "$bin" evaluate pipelines/drivers_helsinki.yaml --model "$d=$m" --data data/drivers/dataset \
      --generic models/generic.onnx --whole-trips --out "$out/eval_${d}_$n.md" >"$out/eval_${d}_$n.log" 2>&1
    rows+="| $n | $(cols "$d" personalized "$out/eval_${d}_$n.md") | $(band "$d" "$out/eval_${d}_$n.md") | $(cols "$d" generic "$out/eval_${d}_$n.md") |"$'\n'
  done
  rows+="| all (shipped) | $(cols "$d" personalized "$shipped") | $(band "$d" "$shipped") | $(cols "$d" generic "$shipped") |"$'\n'
  section+="

**$d** ($(trips "$d" "$shipped") whole test trips)

| training trips | fine-tuned MAE km/h | RMSE km/h | Wh/km vs true | route error drawn | band: drives alone | with the route error | generic MAE km/h | RMSE km/h | Wh/km vs true |
|---|---|---|---|---|---|---|---|---|---|
${rows%$'\n'}"
done
echo "$section" | python3 scripts/report_section.py "$report"
echo "$section"

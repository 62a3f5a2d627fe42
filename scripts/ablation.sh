#!/usr/bin/env bash
# The paper's full driver model, ablated: feature set (base / paper) × the
# cell-state path c^D (off / on) × the rollout (the PID's past states, as in
# training / autoregressive, the model's own prediction as its past).
#
#   scripts/ablation.sh BIN REPORT [train flags…]
#
# Each of the four networks is trained from scratch on every persona's
# training trips with the same flags and seed (so they differ only in what is
# ablated), then `bev-batch evaluate` scores it as every persona's model on
# their held-out test trips, once with each rollout. Appends (or replaces) the
# "Ablation" section of REPORT (Markdown). Models and logs go to out/ablation/.
# With RESUME=--resume, a training with a checkpoint continues from it (one
# that finished is not run again); one without starts afresh.
set -euo pipefail
resume() { if [ -n "${RESUME:-}" ] && [ -f "$1/r0/state.json" ]; then echo --resume; fi; }
bin=$1 report=$2
shift 2
out=out/ablation
mkdir -p "$out"
drivers="aggressive calm normal"
rows=""
for variant in base:off base:on paper:off paper:on; do
  set=${variant%%:*} cd=${variant##*:}
  name="${set}_cd-$cd"
  m="$out/$name.onnx"
  flags=(--features "$set")
  [ "$cd" = on ] && flags+=(--cell-path)
  "$bin" train --data data/drivers/dataset --drivers $drivers --out "$m" --driver-id "abl_$name" "${flags[@]}" \
    --checkpoint-dir "$out/$name.ckpt" --quiet "$@" $(resume "$out/$name.ckpt") >"$out/train_$name.log" 2>&1
  # "…: best epoch 7 of 10 (validation loss 0.2012, RMSE 5.31 km/h; …), restart …, 2.1 s (…)"
  val=$(grep -o 'validation loss [0-9.]*' "$out/train_$name.log" | tail -1 | awk '{print $3}')
  wall=$(grep -o ', [0-9]* s (' "$out/train_$name.log" | tail -1 | tr -dc '0-9')
  models=()
  for d in $drivers; do models+=("$d=$m"); done
  "$bin" evaluate pipelines/drivers_helsinki.yaml --model "${models[@]}" --data data/drivers/dataset \
    --generic "$m" --out "$out/eval_$name.md" >"$out/eval_$name.log" 2>&1
  for profile in paper autoregressive; do
    # Columns of evaluate's table: 5 MAE, 8 Wh/km vs true, 11 p95 |a|, 12 p95 |jerk|.
    cell() { for d in $drivers; do grep -m1 "^| $d | $profile |" "$out/eval_$name.md" | awk -F'|' -v c="$1" '{gsub(/^ +| +$/, "", $c); print $c}'; done | paste -sd/ | sed 's|/| / |g'; }
    rollout=$([ "$profile" = paper ] && echo pid || echo autoregressive)
    rows+="| $set | $cd | $rollout | $val | $(cell 5) | $(cell 8) | $(cell 11) | $(cell 12) | ${wall:-?} |"$'\n'
  done
done
section="## Ablation: feature set × cell-state path × rollout

Made by \`scripts/ablation.sh\` (\`just ablation\`, run by \`just train\`): four networks trained from scratch on
all three personas' training trips with the same flags and seed (\`$*\`), each scored as every
persona's model on their test trips (aggressive / calm / normal). \`base\`: the shipped models' road
features; \`paper\`: base + elevation, absolute heading, road class, link and the start-stop indicator.
c^D: the decoder's cell starts from the encoders' fused final cells (else zero). Rollout \`pid\`: past
states from the PID (as in training); \`autoregressive\`: from the model's own prediction. The paper's
inference otherwise (first 10 m of each window, Butterworth, no drawn stops); p95 against the true
trace's in brackets.

| features | c^D | rollout | validation loss | speed MAE km/h | Wh/km vs true | p95 \\|a\\| m/s² | p95 \\|jerk\\| m/s³ | training s |
|---|---|---|---|---|---|---|---|---|
$rows"
printf '%s' "$section" | python3 scripts/report_section.py "$report"
printf '%s' "$section"

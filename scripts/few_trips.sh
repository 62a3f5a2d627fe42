#!/usr/bin/env bash
# How many trips does a new driver need before a model fine-tuned from the
# generic one beats the generic model on that driver's held-out test trips?
#
#   scripts/few_trips.sh BIN DRIVER "N1 N2 …" [train flags…]
#
# For each N: `bev-batch train --init models/generic.onnx --drivers DRIVER
# --max-train-trips N`, then `bev-batch evaluate` on DRIVER's test split; prints
# one Markdown row per N (speed MAE/RMSE and Wh/km error of the fine-tuned
# model next to the generic model's). Models go to out/few_trips/.
set -euo pipefail
bin=$1 driver=$2 counts=$3
shift 3
out=out/few_trips
mkdir -p "$out"
echo "| training trips | fine-tuned MAE km/h | RMSE km/h | Wh/km vs true | generic MAE km/h | RMSE km/h | Wh/km vs true |"
echo "|---|---|---|---|---|---|---|"
for n in $counts; do
  m="$out/${driver}_$n.onnx"
  "$bin" train --data data/drivers/dataset --drivers "$driver" --init models/generic.onnx --out "$m" \
    --driver-id "$driver" --max-train-trips "$n" --quiet --checkpoint-dir "$out/${driver}_$n.ckpt" "$@" >"$out/train_${driver}_$n.log" 2>&1
  "$bin" evaluate pipelines/drivers_helsinki.yaml --model "$driver=$m" --data data/drivers/dataset \
    --generic models/generic.onnx --out "$out/eval_${driver}_$n.md" >/dev/null
  own=$(grep "^| $driver | personalized |" "$out/eval_${driver}_$n.md" | awk -F'|' '{print $5"|"$6"|"$8}')
  gen=$(grep "^| $driver | generic |" "$out/eval_${driver}_$n.md" | awk -F'|' '{print $5"|"$6"|"$8}')
  echo "| $n |$own|$gen|"
done

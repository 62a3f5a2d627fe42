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
  echo "The same evaluation on the test trips \`ingest\` kept whole (\`--whole-trips\`). A split trip's pieces"
  echo "start and end moving; \`ingest\` runs their PID profile (and so the models' past) from the recorded"
  echo "speed at the first metre and without a stop at the last, but the drawn stops and the models' own"
  echo "predictions know nothing of the cut, so pieces still weigh on their energy."
  echo
  cat out/driver_eval_whole.md
} | python3 scripts/report_section.py "$report"
# The smoothing constant: the same whole-trip evaluation at three cutoffs
# (the driver stage's `cutoff_per_m` edited in a copy of the pipeline).
sweep=out/cutoff_sweep
mkdir -p "$sweep"
for c in 0.05 0.1 0.2; do
  sed "s/^    cutoff_per_m: .*/    cutoff_per_m: $c/" pipelines/drivers_helsinki.yaml >pipelines/.cutoff_$c.yaml
  "$bin" evaluate pipelines/.cutoff_$c.yaml --data data/drivers/dataset --generic models/generic.onnx \
    --whole-trips --out "$sweep/c$c.md" >/dev/null
  rm pipelines/.cutoff_$c.yaml
done
python3 - "$sweep" <<'PY' | python3 scripts/report_section.py "$report"
import sys
cut = ["0.05", "0.1", "0.2"]
rows = {}
for c in cut:
    for line in open(f"{sys.argv[1]}/c{c}.md"):
        f = [x.strip() for x in line.split("|")]
        if len(f) == 14 and f[2] in ("paper", "crossfade", "overlap", "personalized", "generic"):
            rows.setdefault((f[1], f[2]), {})[c] = (float(f[6]), f[7], f[11])
print("## Smoothing constant: `cutoff_per_m` on whole test trips\n")
print("Made by `scripts/eval_report.sh`: the whole-trip evaluation above with the driver stage's")
print("`cutoff_per_m` at 0.05, 0.1 (the pipeline's) and 0.2. Wh/km (against the true trace; `personalized` and")
print("`generic`, with drawn stops, against `recorded_time`), its change from 0.05 to 0.1, and the 95th percentile")
print("of |jerk| against the true trace's. `personalized` is the engine's estimate (the driver stage's defaults, the")
print("mean over 32 drives with the driver's stops drawn).\n")
print("| driver | profile | Wh/km @ 0.05 | @ 0.1 | @ 0.2 | 0.05 → 0.1 | p95 \\|jerk\\| @ 0.05 | @ 0.1 | @ 0.2 |")
print("|---|---|---|---|---|---|---|---|---|")
for (d, p), r in rows.items():
    swing = 100 * (r["0.1"][0] / r["0.05"][0] - 1)
    wh = " | ".join(f"{r[c][0]:.1f} ({r[c][1]})" for c in cut)
    jerk = " | ".join(r[c][2] for c in cut)
    print(f"| {d} | {p} | {wh} | {swing:+.1f} % | {jerk} |")
PY
# How the shipped models were trained: each model's own training summary
# (`bev_batch.training`, as `bev-batch model` prints it), so the table is
# always the models' and not a copy.
for m in generic sumo_calm sumo_normal sumo_aggressive sumo_calm.r1 sumo_calm.r2 sumo_aggressive.r1 sumo_aggressive.r2; do
  if [ -f "models/$m.onnx" ]; then printf '%s\t' "$m"; "$bin" model "models/$m.onnx" | sed -n 's/^  training: //p'; fi
done | python3 -c "$(cat <<'PY'
import json, sys
print("## How the models were trained\n")
print("Made by `scripts/eval_report.sh` from each shipped model's training summary (`bev-batch model M`), as")
print("`just train` trained them on this 2-core machine (debug build; the native kernels of `crates/nn` are")
print("compiled optimised in every profile). Validation loss: MSE of the standardized speed over the validation")
print("windows of the model's drivers.\n")
print("| model | from | drivers | training windows | windows per epoch | Adam lr (decay; last) | epochs run (best) | stopped | validation loss (RMSE km/h) | windows/s | wall s |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for line in sys.stdin:
    name, js = line.rstrip("\n").split("\t", 1)
    t = json.loads(js)
    base = t["init"].split("/")[-1] if t.get("init") else "scratch"
    lr = "%g" % t["lr"]
    if t.get("lr_decay"):
        lr += " (× %g; %.2g)" % (t["lr_decay"], t["lr_last"])
    wpe = t.get("windows_per_epoch") or "all"
    print("| %s.onnx | %s | %s | %d | %s | %s | %d (%d) | %s | %.4f (%.2f) | %.0f | %.0f |" % (
        name, base, " ".join(t["drivers"]), t["windows_train"], wpe, lr, t["epochs_run"], t["best_epoch"],
        t["stopped"], t["best_val_loss"], t["best_val_rmse_kph"], t.get("windows_per_s", 0), t["wall_s"]))
PY
)" | python3 scripts/report_section.py "$report"

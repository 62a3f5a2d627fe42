#!/usr/bin/env bash
# A fair test on drivers the generic model never saw: leave one persona out.
#
#   scripts/loo.sh BIN REPORT "HELD-OUT…" "GENERIC FLAGS" "TUNE FLAGS" DATA…
#
# For each held-out persona P: a generic model trained on every other
# persona in DATA (`GENERIC FLAGS`), P's model fine-tuned from it on P's
# training trips only (`TUNE FLAGS`), and `bev-batch evaluate` on P's test
# trips (routes no model saw) with that generic model beside it. Appends (or
# replaces) the "Leave one persona out" section of REPORT, one row per
# persona with the issue's bar beside it. Models and logs go to out/loo/.
# With RESUME=--resume, a training with a checkpoint continues from it (one
# that finished is not run again); one without starts afresh. With
# HELDOUT=DIR (a dataset `ingest` made of trips on routes no model saw, `just
# heldout`) adds the same scoring on all of its whole trips, ~170 per persona
# against the test split's 27-28: the fair test's means to about ±1.5 %.
# With SECOND=DIR (the second region's dataset, `just second-region`) adds
# every trip there of each held-out persona it has, scored the same way: the
# fair test on a map no model saw, by models that never saw the persona.
# SCORE_ONLY=1 the models already in out/loo/ are scored with their weights
# as they are, their stop behaviour learned again from the data (`bev-batch
# stops`, the fine-tuned one with its generic model as the prior: what
# `train` would store now), after a change to inference, to how
# stops are learned or to how the data is ingested; a persona without its
# two models is still trained. Either way each fine-tuned model's route
# error is measured on its persona's validation trips (`bev-batch
# route-error`), and a table says how the uncertainty band holds the
# persona's trips with it.
set -euo pipefail
resume() { if [ -n "${RESUME:-}" ] && [ -f "$1/r0/state.json" ]; then echo --resume; fi; }
bin=$1 report=$2 held=$3 gen_flags=$4 tune_flags=$5
shift 5
data=("$@")
out=out/loo
mkdir -p "$out"
# Every persona in the data: its per-driver Parquet files.
all=$(for d in "${data[@]}"; do ls "$d"/*.parquet; done | xargs -n1 basename | sed 's/\.parquet$//' | sort -u | tr '\n' ' ')
# The personalized profile's and the PID's order and ranked pairs in an evaluation.
ranking_lines() { grep -E "^- (personalized|pid): ranks|^- (personalized|pid): .*order" "$1"; }
rows="" new_rows="" second_rows="" band_rows=""
second_held=()
for p in $held; do
  others=$(echo $all | tr ' ' '\n' | grep -vx "$p" | tr '\n' ' ')
  gen="$out/generic_without_$p.onnx"
  own="$out/$p.onnx"
  if [ -z "${SCORE_ONLY:-}" ] || [ ! -f "$gen" ] || [ ! -f "$own" ]; then
    # shellcheck disable=SC2086
    "$bin" train --data "${data[@]}" --drivers $others --out "$gen" --driver-id "generic_without_$p" \
      --checkpoint-dir "$out/generic_without_$p.ckpt" --quiet $gen_flags $(resume "$out/generic_without_$p.ckpt") >"$out/train_generic_without_$p.log" 2>&1
    # shellcheck disable=SC2086
    "$bin" train --data "${data[@]}" --drivers "$p" --init "$gen" --out "$own" --driver-id "$p" \
      --checkpoint-dir "$out/$p.ckpt" --quiet $tune_flags $(resume "$out/$p.ckpt") >"$out/train_$p.log" 2>&1
  else
    # shellcheck disable=SC2086
    "$bin" stops "$gen" --data "${data[@]}" --drivers $others >"$out/stops_generic_without_$p.log" 2>&1
    "$bin" stops "$own" --data "${data[@]}" --drivers "$p" --prior "$gen" >"$out/stops_$p.log" 2>&1
  fi
  # Its error on a route, for the band (too few validation trips: none, and the table says so).
  "$bin" route-error "$own" --pipeline pipelines/drivers_helsinki.yaml --data "${data[@]}" --drivers "$p" >"$out/route_error_$p.log" 2>&1 ||
    echo "loo.sh: route-error of $own failed (see $out/route_error_$p.log)" >&2
  "$bin" evaluate pipelines/drivers_helsinki.yaml --model "$p=$own" --data "${data[@]}" --generic "$gen" \
    --out "$out/eval_$p.md" >"$out/eval_$p.log" 2>&1
  "$bin" evaluate pipelines/drivers_helsinki.yaml --model "$p=$own" --data "${data[@]}" --generic "$gen" \
    --whole-trips --out "$out/eval_${p}_whole.md" --table "$out/eval_${p}_whole.parquet" >"$out/eval_${p}_whole.log" 2>&1
  # The mean per-trip Wh/km error's 95 % interval (Student's t), personalized and generic, whole trips.
  spread=$("$BEV_BATCH_HOME/venv/bin/python" scripts/eval_table.py "$out/eval_${p}_whole.parquet" personalized generic)
  if [ -n "${HELDOUT:-}" ]; then
    "$bin" evaluate pipelines/drivers_helsinki.yaml --model "$p=$own" --data "$HELDOUT" --generic "$gen" \
      --all-trips --whole-trips --out "$out/eval_${p}_new.md" --table "$out/eval_${p}_new.parquet" >"$out/eval_${p}_new.log" 2>&1
  fi
  # Columns of evaluate's table: 5 MAE, 8 Wh/km vs true, 10 signals passed below 5 km/h, 11 p95 |a|, 12 p95 |jerk|, 13 pooled Wh/km vs true.
  col() { grep -m1 "^| $p | $1 |" "$out/eval_$p${3:-}.md" | awk -F'|' -v c="$2" '{gsub(/^ +| +$/, "", $c); print $c}'; }
  if [ -n "${SECOND:-}" ] && [ -f "$SECOND/$p.parquet" ]; then
    "$bin" evaluate pipelines/drivers_helsinki.yaml --model "$p=$own" --data "$SECOND/$p.parquet" --generic "$gen" \
      --all-trips --out "$out/eval_${p}_second.md" --table "$out/eval_${p}_second.parquet" >"$out/eval_${p}_second.log" 2>&1
    second_rows+="$("$BEV_BATCH_HOME/venv/bin/python" scripts/loo_spread.py "$out/eval_${p}_second.parquet" "$p") $(col personalized 11 _second) / $(col true 11 _second) | $(col personalized 12 _second) / $(col true 12 _second) |"$'\n'
    second_held+=("$p=$own")
  fi
  if [ -n "${HELDOUT:-}" ]; then
    new_rows+="$("$BEV_BATCH_HOME/venv/bin/python" scripts/loo_spread.py "$out/eval_${p}_new.parquet" "$p") $(col personalized 10 _new) / $(col true 10 _new) |"$'\n'
  fi
  # The band table's row of an evaluation (its last `| p | personalized |` row), column $2.
  band() { { grep "^| $p | personalized |" "$out/eval_$p$1.md" || true; } | tail -1 | awk -F'|' -v c="$2" '{gsub(/^ +| +$/, "", $c); print $c}'; }
  band_rows+="| $p | $(band _whole 6) | $(band _whole 7) | $(band _whole 9) |"
  if [ -n "${HELDOUT:-}" ]; then band_rows+=" $(band _new 6) | $(band _new 7) | $(band _new 9) |"; fi
  band_rows+=" $(band _whole 5) |"$'\n'
  rows+="| $p | $(col true 10) | $(col personalized 5) / $(col personalized 8) / $(col personalized 10) | $(col personalized 8 _whole) / $(col generic 8 _whole) / $(col pid 8 _whole) | $(col personalized 13 _whole) / $(col generic 13 _whole) / $(col pid 13 _whole) | $spread | $(col paper 5) / $(col paper 8) | $(col crossfade 5) / $(col crossfade 8) | $(col overlap 5) / $(col overlap 8) | $(col generic 5) / $(col generic 8) | $(col pid 8) |"$'\n'
done
# The held-out personas ranked against each other, each by its own
# leave-one-out model (no model saw the persona it scores), paired over the
# whole test trips they both drove. `--generic` is only required by
# `evaluate`: its rows are not shown (the shipped generic model saw three of
# the personas).
models=()
for p in $held; do models+=("$p=$out/$p.onnx"); done
"$bin" evaluate pipelines/drivers_helsinki.yaml --model "${models[@]}" --data "${data[@]}" --generic models/generic.onnx \
  --whole-trips --out "$out/eval_ranking.md" >"$out/eval_ranking.log" 2>&1
ranking=$(python3 - "$out/eval_ranking.md" <<'PY'
import sys
lines = open(sys.argv[1]).read().splitlines()
keep = ("personalized", "pid")
out = []
for i, l in enumerate(lines):
    if l.startswith("Drivers by true Wh/km"):
        out.append(l)
        out += [x for x in lines[i + 1:] if x.startswith("- ") and x[2:].split(":")[0] in keep and "order" in x]
        out.append("")
    if l.startswith("| pair |"):
        head = [c.strip() for c in l.strip("|").split("|")]
        cols = [head.index(c) for c in ("pair", "trips", "true") + keep]
        for row in lines[i:]:
            if not row.startswith("|"):
                break
            cells = [c.strip() for c in row.strip("|").split("|")]
            out.append("| " + " | ".join(cells[c] for c in cols) + " |")
        out.append("")
    if l.startswith("- ") and "pairs right" in l and l[2:].split(":")[0] in keep:
        out.append(l)
print("\n".join(out))
PY
)
new_section=""
if [ -n "${HELDOUT:-}" ]; then
  "$bin" evaluate pipelines/drivers_helsinki.yaml --model "${models[@]}" --data "$HELDOUT" --generic models/generic.onnx \
    --all-trips --whole-trips --out "$out/eval_ranking_new.md" >"$out/eval_ranking_new.log" 2>&1
  new_ranking=$(ranking_lines "$out/eval_ranking_new.md")
  new_section="
**On new routes** (\`$HELDOUT\`: the same SUMO personas on random routes drawn with another seed,
\`just heldout\`; every whole trip, none in any model's training): the same
leave-one-out models, their mean whole-trip Wh/km error with its 95 % interval (Student's t over the trips;
personalized and generic against the trace in its recorded time, the PID against the floored one) and MAE.
Six times the trips of the test split: the means are known to about ±1.5 % instead of ±4–5 %.

| held out | whole trips | personalized | generic | PID | MAE km/h: personalized / generic | signals passed below 5 km/h: personalized / true |
|---|---|---|---|---|---|---|
$new_rows
Ranked against each other on these routes (as above):
$new_ranking
"
fi
# Whose error it is: the routes' (every persona's error on a route, averaged)
# against what is left of each persona's beyond it.
route_args=("@whole test trips")
for p in $held; do route_args+=("$p=$out/eval_${p}_whole.parquet"); done
if [ -n "${HELDOUT:-}" ]; then
  route_args+=("@new routes")
  for p in $held; do route_args+=("$p=$out/eval_${p}_new.parquet"); done
fi
routes_section=""
# With fewer than three personas a route's mean is mostly their own error.
if [ "$(echo $held | wc -w)" -ge 3 ]; then
# A failure here costs the table, not the section the trainings above made.
routes_table=$("$BEV_BATCH_HOME/venv/bin/python" scripts/loo_routes.py "${route_args[@]}" 2>"$out/loo_routes.err") ||
  routes_table="(not computed: scripts/loo_routes.py: $(tail -1 "$out/loo_routes.err"))"
routes_section="
**Whose error it is** (\`scripts/loo_routes.py\`): every persona drives the same routes, so over the routes all of them
drove, the mean of the *other* personas' personalized errors on a route is that route's own as far as this persona's
model has no part in it, shared by every driver (what the map, the features, the energy model or every model alike get
wrong there); what is left of a persona's mean error beyond it is its model's about that driver. r: the correlation of
the persona's per-trip errors with the others' mean on the same trips.

$routes_table
"
fi
band_new_head="" band_new_rule=""
if [ -n "${HELDOUT:-}" ]; then
  band_new_head=" new routes: inside, drives alone | with the route error: below / inside / above | error s.d. in the band's s.d.: alone / with it |"
  band_new_rule="---|---|---|"
fi
bands_section="
**Does the band hold the trips** (\`bev-batch route-error\`, each leave-one-out model measured on its persona's whole
validation trips; \`evaluate\`'s band table): the share of the persona's trips inside the P10–P90 of their drives
(which lights are red, each stop's braking and pulling away, the standing), and with the model's route error drawn
into them as the uncertainty stage draws it (10 / 80 / 10 % when the band is calibrated); the error's s.d. in the band's
(1 when calibrated). None of these models saw the persona's trips but its training ones.

| held out | whole test trips: inside, drives alone | with the route error: below / inside / above | error s.d. in the band's s.d.: alone / with it |$band_new_head route error |
|---|---|---|---|$band_new_rule---|
$band_rows"
second_section=""
if [ ${#second_held[@]} -gt 0 ]; then
  "$bin" evaluate pipelines/drivers_helsinki.yaml --model "${second_held[@]}" --data "$SECOND" --generic models/generic.onnx \
    --all-trips --out "$out/eval_ranking_second.md" >"$out/eval_ranking_second.log" 2>&1
  second_ranking=$(ranking_lines "$out/eval_ranking_second.md")
  second_section="
**On the second region** (\`$SECOND\`: the personas of the Kotka map, \`just second-region\`, every trip): the same
leave-one-out models, trained on Helsinki only and on none of the persona's trips but its Helsinki training trips,
scored as on the new routes. Most of Kotka's metres are beyond the models' training (its 35–105 km/h limits
against Helsinki's 10–40), where the driver stage drives the PID profile × the driver's learned cruise ratio, as hard
as the driver accelerates and brakes, over their braking onset (\`beyond_training: pid\`); the generic model
without the persona the same way, with its own. No signals: no stops drawn.

| held out | trips | personalized | generic | PID | MAE km/h: personalized / generic | p95 \\|a\\| m/s²: personalized / true | p95 \\|jerk\\| m/s³: personalized / true |
|---|---|---|---|---|---|---|---|
$second_rows
Ranked against each other on the second region (as above):
$second_ranking
"
fi
section="## Leave one persona out

Made by \`scripts/loo.sh\` (\`just loo\`, run by \`just train\`). Per held-out persona: a generic model trained on
the other personas (\`$gen_flags\`), the persona's model fine-tuned from it on its own training trips
(\`$tune_flags\`), scored on its test trips (routes no model saw), Leaf. \`personalized\`: the engine's estimate
(the driver stage's defaults, \`seams: overlap\`, with the driver's stops drawn at signals: the expected drive,
its MAE and Wh/km the means over \`evaluate\`'s 32 seeded drives per trip, its Wh/km against the trace in its
recorded time, standing included); \`generic\`: the generic model the same way with its own learned
stops (the average of the other personas'; the drives are seeded by the route, so both meet the same signals red); \`paper\`: the paper's inference (\`seams: first\`, the model's own
signals); \`crossfade\`, \`overlap\`: with those seams and the model's own signals; the last three and the PID
against the trace on the floored time base.
\`whole trips\`: the same, scored only on the test trips \`ingest\` kept whole (a split trip's pieces start
and end moving: the PID, and so the models' past, starts and ends as recorded, the drawn stops do not know the cut).
Wh/km vs true is the mean of the trips' errors; \`pooled\`, the error of all trips' energy over all their distance
(what a fleet's total is off by; a short trip weighs less); the interval, Student's t over the trips' errors, is how
far the mean error itself is known (a personalized model can only be shown closer than the generic one by more than that).
The issue's bar: personalized Wh/km within ±3 %, at least 2× closer than the PID's and the generic model's,
MAE below the generic model's, signal stop share within ±10 points.${SCORE_ONLY:+
Scored with \`SCORE_ONLY=1\`: the weights already in out/loo/, as they were trained, their stops learned again (\`bev-batch stops\`), on the data as it is now.}

| held out | signals stopped at (true) | personalized: MAE km/h / Wh/km vs true / signals stopped at | whole trips: personalized / generic / PID Wh/km vs true | whole trips, pooled: personalized / generic / PID | whole trips, mean error and its 95 % interval: personalized / generic | paper: MAE / Wh/km | crossfade: MAE / Wh/km | overlap: MAE / Wh/km | generic: MAE / Wh/km | PID: Wh/km |
|---|---|---|---|---|---|---|---|---|---|---|
$rows
**Ranked against each other** (whole test trips): every held-out persona by its own leave-one-out model,
the personalized profile and the PID against the true traces, paired over the trips both drove (a difference
counts when its 95 % interval excludes 0 and it is at least 1 % of the pair's Wh/km; a pair counts when the
true difference does).

$ranking
$new_section$routes_section$bands_section$second_section"
printf '%s' "$section" | python3 scripts/report_section.py "$report"
printf '%s' "$section"

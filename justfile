# bev-batch tasks. `just demo` and `just test` are the quick start.
set shell := ["bash", "-euo", "pipefail", "-c"]

export BEV_BATCH_HOME := env_var_or_default("BEV_BATCH_HOME", home_directory() / ".cache/bev-batch")
export CARGO_TARGET_DIR := env_var_or_default("CARGO_TARGET_DIR", justfile_directory() / "target")
bin := CARGO_TARGET_DIR / "debug/bev-batch"
python := BEV_BATCH_HOME / "venv/bin/python"
# How the shipped models are trained (docs/driver-training.md): epochs of
# sampled windows until early stopping (the epoch cap bounds the time), Adam
# at 1e-3 halved after every epoch that does not improve — the paper's
# constant 1e-4 (`train`'s default) reached the same validation loss in 2–3×
# the windows, which put `just train` over two hours; stopping once the rate
# is below 1e-5 (the epochs after it moved the best validation loss by
# < 1 %); one restart (a second gained 0.6 %).
train_budget := "--epochs 40 --patience 5 --batch 64 --lr 1e-3 --lr-decay 0.5 --lr-min 1e-5 --windows-per-epoch 15000 --val-windows 6000"
tune_budget := "--epochs 30 --patience 4 --batch 64 --lr 1e-3 --lr-decay 0.5 --lr-min 1e-5 --windows-per-epoch 8000"
# The ablation's networks and the leave-one-out generic models are trained
# from scratch, each on the same smaller budget.
# The personas `just drivers` simulates and ingests, and those `just loo` holds out in turn.
personas_trips := "calm=data/drivers/sumo/calm.fcd.parquet normal=data/drivers/sumo/normal.fcd.parquet aggressive=data/drivers/sumo/aggressive.fcd.parquet eco=data/drivers/sumo/eco.fcd.parquet brisk=data/drivers/sumo/brisk.fcd.parquet cruiser=data/drivers/sumo/cruiser.fcd.parquet racer=data/drivers/sumo/racer.fcd.parquet"
loo_held_out := "calm normal aggressive eco brisk cruiser racer"
ablation_budget := "--epochs 12 --patience 3 --batch 64 --lr 1e-3 --lr-decay 0.5 --lr-min 1e-5 --windows-per-epoch 12000 --val-windows 4000 --seed 7"

# List recipes.
default:
    @just --list

# Fetch and prepare everything the demo and tests need (idempotent).
setup:
    scripts/setup.sh

# Build the command-line tool.
build:
    cargo build --bins

# Local Valhalla tiles (idempotent): Helsinki on the SYNTHETIC hill terrain; Kotka (E18) without a DEM.
tiles: setup build
    {{bin}} valhalla terrain --out data/valhalla/dem-synthetic
    {{bin}} valhalla build --pbf "$BEV_BATCH_HOME/osm/Helsinki.osm.pbf" --dem data/valhalla/dem-synthetic --out data/valhalla/helsinki
    {{bin}} valhalla build --pbf "$BEV_BATCH_HOME/osm/Kotka.osm.pbf" --out data/valhalla/kotka

# Set up, build and run the demo pipeline (urban vs hilly vs fastest road).
demo: setup build tiles
    {{bin}} run pipelines/urban_vs_hilly.yaml

# The freeway scenario: E18 motorway vs arterial vs residential in Kotka (flat elevation).
freeway: setup build tiles
    {{bin}} run pipelines/freeway_suburban.yaml

# The demo's routes and drivers at −10, 20 and 32 °C (cabin heating and cooling).
winter: setup build tiles
    {{bin}} run pipelines/winter_vs_summer.yaml

# Each SUMO driver's eco-delta against the calm driver (not the PID) on the demo's routes.
eco: setup build tiles
    {{bin}} run pipelines/eco_vs_calm.yaml

# The EPA drive cycles on three BEVs.
epa: build
    {{bin}} run pipelines/epa_cycles.yaml

# Fit the Leaf preset to its EPA dyno energy (UDDS, HWFET; US06 held out): docs/calibration.md.
calibrate: build
    {{bin}} calibrate data/calibration/leaf_epa.yaml --out out/calibration/leaf_calibrated.yaml

# Run the whole test suite (Rust, then the Python readers of our outputs).
test: setup build tiles
    cargo test --workspace --no-fail-fast
    {{python}} tests/python/check_outputs.py {{bin}}
    {{python}} tests/python/check_visuals.py {{bin}}
    {{python}} tests/python/check_dem.py {{bin}}

# Benchmarks: throughput and ratios, printed (release builds).
bench: setup tiles
    cargo bench -p bev-nn --bench lstm
    cargo bench --bench energy
    cargo bench --bench pid
    cargo bench --bench driver
    cargo bench --bench kernels
    cargo bench --bench fleet
    cargo bench --bench memory

# Fuzz the parsers, each target SECONDS (needs nightly and cargo-fuzz).
fuzz SECONDS="600":
    scripts/fuzz.sh {{SECONDS}}

# SUMO driver traces (7 EIDM personas × 260 trips) → training data in data/drivers/.
drivers: setup build tiles
    scripts/setup.sh sumo
    "$BEV_BATCH_HOME/sumo-venv/bin/python" scripts/make_drivers.py --out data/drivers/sumo
    {{bin}} ingest pipelines/driver_data.yaml --out data/drivers/dataset --trips {{ personas_trips }}

# Resumable (`just train --resume`): generic model, fine-tunes, ensembles, reports/driver_eval.md with its ablation, leave-one-persona-out and second-region sections.
train RESUME="": drivers
    {{bin}} train --data data/drivers/dataset --drivers calm normal aggressive --out models/generic.onnx {{train_budget}} {{RESUME}}
    # Each model's error on a route, measured on its drivers' validation trips: the uncertainty stage draws it into its band. The generic model's first: the models fine-tuned from it hold it as their prior (`bev_batch.route_error_prior`).
    {{bin}} route-error models/generic.onnx --pipeline pipelines/drivers_helsinki.yaml --data data/drivers/dataset --drivers calm normal aggressive
    for d in calm normal aggressive; do {{bin}} train --data data/drivers/dataset --drivers $d --init models/generic.onnx --out models/sumo_$d.onnx --driver-id $d {{tune_budget}} {{RESUME}}; done
    # The demo drivers' model ensembles (the uncertainty stage's model spread): two more restarts each, seeds 8 and 9.
    for d in calm aggressive; do for r in 1 2; do {{bin}} train --data data/drivers/dataset --drivers $d --init models/generic.onnx --out models/sumo_$d.r$r.onnx --driver-id $d --seed $((7 + r)) {{tune_budget}} {{RESUME}}; done; done
    for d in calm normal aggressive; do {{bin}} route-error models/sumo_$d.onnx --pipeline pipelines/drivers_helsinki.yaml --data data/drivers/dataset --drivers $d; done
    scripts/eval_report.sh {{bin}} reports/driver_eval.md
    RESUME="{{RESUME}}" scripts/ablation.sh {{bin}} reports/driver_eval.md {{ablation_budget}}
    just --no-deps bin={{bin}} heldout
    just --no-deps bin={{bin}} second-region
    RESUME="{{RESUME}}" HELDOUT=data/drivers/dataset_heldout SECOND=data/drivers/dataset_kotka scripts/loo.sh {{bin}} reports/driver_eval.md "{{ loo_held_out }}" "{{ablation_budget}}" "{{tune_budget}}" data/drivers/dataset

# The paper's full model ablated (feature set × c^D × rollout) into reports/driver_eval.md.
ablation: drivers
    scripts/ablation.sh {{bin}} reports/driver_eval.md {{ablation_budget}}

# Leave one persona out (HELD: the personas held out in turn) into reports/driver_eval.md, on the test split, on new routes and on the second region (made again first, with its own section).
loo HELD=loo_held_out: drivers heldout second-region
    HELDOUT=data/drivers/dataset_heldout SECOND=data/drivers/dataset_kotka scripts/loo.sh {{bin}} reports/driver_eval.md "{{HELD}}" "{{ablation_budget}}" "{{tune_budget}}" data/drivers/dataset

# The personas on 240 random routes drawn with another seed (no model trains on them): the leave-one-out test's new routes.
heldout: setup build tiles
    scripts/setup.sh sumo
    "$BEV_BATCH_HOME/sumo-venv/bin/python" scripts/make_drivers.py --out data/drivers/sumo_heldout --trips 240 --seed 11
    {{bin}} ingest pipelines/driver_data.yaml --out data/drivers/dataset_heldout --trips {{ replace(personas_trips, "sumo/", "sumo_heldout/") }}

# The Helsinki-trained models on the second region (SUMO traces on the Kotka map) into reports/driver_eval.md.
second-region: setup build tiles
    scripts/setup.sh sumo
    "$BEV_BATCH_HOME/sumo-venv/bin/python" scripts/make_drivers.py --pbf "$BEV_BATCH_HOME/osm/Kotka.osm.pbf" --trips 80 --personas calm normal aggressive --out data/drivers/sumo_kotka
    {{bin}} ingest pipelines/driver_data_kotka.yaml --out data/drivers/dataset_kotka --trips calm=data/drivers/sumo_kotka/calm.fcd.parquet normal=data/drivers/sumo_kotka/normal.fcd.parquet aggressive=data/drivers/sumo_kotka/aggressive.fcd.parquet
    scripts/second_region.sh {{bin}} reports/driver_eval.md data/drivers/dataset_kotka

# How many trips a new driver needs to beat the generic model: the report's "How many trips" section.
few-trips DRIVERS="aggressive normal": build
    scripts/few_trips.sh {{bin}} reports/driver_eval.md "{{DRIVERS}}" "1 5 20 40" {{tune_budget}}

# The crate's import graph: cycles and upward imports (exit 1 on either; CI runs it).
imports:
    python3 scripts/import_graph.py

# `just test` builds no dependency a second time after `just demo` (exit 1 naming the crates whose features differ).
build-graph:
    scripts/check_build_graph.sh

# Remake report.html / report.md of a run directory.
report DIR:
    {{bin}} report {{DIR}}

# Check a pipeline file.
validate FILE:
    {{bin}} validate {{FILE}}

# deploy/slurm/ on a throwaway one-node Slurm here (root; installs slurm-wlm, munge), vs a single run.
slurm-test: build
    BEV_BATCH={{bin}} PYTHON={{python}} bash scripts/slurm_test.sh

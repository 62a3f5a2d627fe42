"""Read bev-batch outputs back with the tools our users use: polars and DuckDB.

Runs the EPA pipeline into a temporary directory with the given binary and
checks schema, row counts and the energy identities from both readers.
Exit status 0 and a final `N passed, 0 failed` line when all checks pass.
"""
import json
import math
import pathlib
import subprocess
import sys
import tempfile

import duckdb
import polars as pl

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(pathlib.Path(__file__).parent))
from checks import check, finish  # noqa: E402
BIN = sys.argv[1]


with tempfile.TemporaryDirectory() as out:
    r = subprocess.run([BIN, "run", "--quiet", "--out", out, str(ROOT / "pipelines/epa_cycles.yaml")],
                       capture_output=True, text=True)
    check("run exits 0", r.returncode == 0, r.stderr)
    agg = pl.read_parquet(f"{out}/aggregates.parquet")
    check("polars reads 9 aggregate rows", agg.height == 9, str(agg.shape))
    check("status all ok", agg["status"].to_list() == ["ok"] * 9)
    check("wh_per_km is Float64", agg.schema["wh_per_km"] == pl.Float64)
    parts = agg.select((pl.col("aero_wh") + pl.col("rolling_wh") + pl.col("grade_wh") + pl.col("inertia_wh")
                        + pl.col("aux_wh") - pl.col("regen_wh") - pl.col("energy_wh")).abs().max()).item()
    check("attribution sums to energy_wh", parts < 1e-6, str(parts))

    con = duckdb.connect()
    n, mean = con.execute(f"select count(*), avg(wh_per_km) from '{out}/aggregates.parquet'").fetchone()
    check("duckdb reads aggregates", n == 9 and math.isclose(mean, agg["wh_per_km"].mean(), rel_tol=1e-12))
    leaf_udds = con.execute(
        f"select wh_per_km from '{out}/aggregates.parquet' where route_id='udds' and vehicle_id='leaf'").fetchone()[0]
    check("udds leaf Wh/km golden", abs(leaf_udds - 147.395) < 1e-3, str(leaf_udds))
    rows, files = con.execute(
        f"select count(*), count(distinct route_id || vehicle_id) from '{out}/trajectories/*.parquet'").fetchone()
    check("duckdb reads all trajectories", files == 9 and rows == 3 * (1370 + 766 + 601), f"{rows} rows {files}")
    last = con.execute(
        f"select energy_wh from '{out}/trajectories/udds+none+leaf.parquet' order by time_s desc limit 1").fetchone()[0]
    check("trajectory ends at the aggregate energy",
          abs(last - agg.filter((pl.col("route_id") == "udds") & (pl.col("vehicle_id") == "leaf"))["energy_wh"][0]) < 1e-9)
    traj = pl.read_parquet(f"{out}/trajectories/us06+none+model3.parquet")
    check("polars reads a trajectory", traj.height == 601 and "soc" in traj.columns)
    m = json.loads(pathlib.Path(out, "manifest.json").read_text())
    check("manifest lists inputs with hashes", len(m["inputs"]) == 4 and all(len(i["sha256"]) == 64 for i in m["inputs"]))

with tempfile.TemporaryDirectory() as out:
    r = subprocess.run([BIN, "run", "--quiet", "--out", out, str(ROOT / "pipelines/urban_vs_hilly.yaml")],
                       capture_output=True, text=True)
    check("demo run exits 0 from the committed cache", r.returncode == 0 and "0 Valhalla requests" in r.stdout,
          r.stdout + r.stderr)
    agg = pl.read_parquet(f"{out}/aggregates.parquet")
    check("demo: 3 routes x 2 drivers x 3 vehicles x 2 profiles",
          agg.height == 36 and set(agg["profile"]) == {"pid", "predicted"} and set(agg["driver_id"]) == {"calm", "aggressive"}
          and set(agg["vehicle_id"]) == {"leaf", "model3", "leaf_epa"}, str(agg.shape))
    causes = [c for c in agg.columns if c.startswith("cause_")]
    gap = agg.select((pl.sum_horizontal(causes) - pl.col("energy_wh")).abs().max()).item()
    check("demo: the energy by cause adds up to energy_wh (polars)", len(causes) == 10 and gap < 1e-9, f"{len(causes)} parts, gap {gap}")
    bands = agg.filter(pl.col("profile") == "predicted")
    check("demo: P10 <= P50 <= P90 of Wh/km on every predicted row",
          bands.height == 18 and bool(((bands["wh_per_km_p10"] <= bands["wh_per_km_p50"]) & (bands["wh_per_km_p50"] <= bands["wh_per_km_p90"])).all()))
    hilly = duckdb.connect().execute(
        f"select avg(wh_per_km) from '{out}/aggregates.parquet' where route_id = 'hilly_synthetic'").fetchone()[0]
    urban = agg.filter(pl.col("route_id") == "urban_helsinki")["wh_per_km"].mean()
    check("demo: hilly costs more per km than urban", hilly > urban, f"{hilly} vs {urban}")
    traj = pl.read_parquet(f"{out}/trajectories/urban_helsinki+calm+leaf.parquet")
    pid = traj.filter(pl.col("profile") == "pid")
    check("demo trajectory: PID time series at 0.1 s", abs(pid["time_s"][1] - pid["time_s"][0] - 0.1) < 1e-9)
    pred = traj.filter(pl.col("profile") == "predicted")
    check("demo trajectory: predicted profile per metre, same length as the route",
          pred.height > 500 and abs(pred["distance_m"][-1] - pid["distance_m"][-1]) < 0.02 * pid["distance_m"][-1],
          f"{pred['distance_m'][-1]} vs {pid['distance_m'][-1]}")
    m = json.loads(pathlib.Path(out, "manifest.json").read_text())
    check("demo manifest: driver models hashed, inference counted",
          [d["id"] for d in m["drivers"]] == ["calm", "aggressive"] and all(len(d["model_sha256"]) == 64 for d in m["drivers"])
          and m["inference"]["windows"] > 0, str(m.get("inference")))

finish()

"""One row of the leave-one-out section's "On new routes" table.

    python scripts/loo_spread.py TABLE.parquet PERSONA

TABLE is `bev-batch evaluate --table` of one persona's trips: prints
`| persona | trips | personalized | generic | PID | MAE |`, each Wh/km error
the mean over the trips with its 95 % interval (Student's t): personalized
and generic against the trace in its recorded time (their drawn stops stand
there), the PID against the floored one, as `evaluate` compares them.
"""
import math
import sys

import pyarrow.parquet as pq

t = pq.read_table(sys.argv[1]).to_pydict()
trips = {}
for trip, prof, w, mae in zip(t["trip_id"], t["profile"], t["wh_per_km"], t["speed_mae_kph"]):
    trips.setdefault(trip, {})[prof] = (w, mae)


def t95(df):
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def spread(prof, ref):
    e = [(r[prof][0] - r[ref][0]) / r[ref][0] * 100 for r in trips.values()]
    n = len(e)
    m = sum(e) / n
    sd = math.sqrt(sum((x - m) ** 2 for x in e) / (n - 1))
    return f"{m:+.1f} ± {t95(n - 1) * sd / math.sqrt(n):.1f} %"


def mae(prof):
    return sum(r[prof][1] for r in trips.values()) / len(trips)


print(
    f"| {sys.argv[2]} | {len(trips)} | {spread('personalized', 'recorded_time')} | {spread('generic', 'recorded_time')} "
    f"| {spread('pid', 'true')} | {mae('personalized'):.2f} / {mae('generic'):.2f} |"
)

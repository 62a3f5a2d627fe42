"""`bev-batch evaluate --table` read per trip, and the mean per-trip Wh/km
error with its 95 % interval: what the leave-one-out section's scripts share
(`scripts/loo_spread.py`, `scripts/loo_routes.py`, `scripts/loo.sh`).

    python scripts/eval_table.py TABLE.parquet PROFILE…

prints each PROFILE's mean error against the trace in its recorded time
with its interval, joined by " / ".
"""
import math
import sys

import pyarrow.parquet as pq


def per_trip(path):
    """{trip: {profile: (Wh/km, speed MAE km/h)}} of one table."""
    t = pq.read_table(path).to_pydict()
    trips = {}
    for trip, prof, w, mae in zip(t["trip_id"], t["profile"], t["wh_per_km"], t["speed_mae_kph"]):
        trips.setdefault(trip, {})[prof] = (w, mae)
    return trips


def errors(trips, prof, ref):
    """{trip: Wh/km error of `prof` against `ref`, %}."""
    return {k: (r[prof][0] - r[ref][0]) / r[ref][0] * 100 for k, r in trips.items()}


def t95(df):
    """Student's t at 95 % (two-sided) for `df` degrees of freedom (Cornish–Fisher)."""
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def spread(trips, prof, ref):
    """The mean of `errors` over the trips and its 95 % interval, as text."""
    e = list(errors(trips, prof, ref).values())
    n = len(e)
    m = sum(e) / n
    sd = math.sqrt(sum((x - m) ** 2 for x in e) / (n - 1))
    return f"{m:+.1f} ± {t95(n - 1) * sd / math.sqrt(n):.1f} %"


if __name__ == "__main__":
    trips = per_trip(sys.argv[1])
    print(" / ".join(spread(trips, p, "recorded_time") for p in sys.argv[2:]))

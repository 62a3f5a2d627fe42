"""One row of the leave-one-out section's "On new routes" table.

    python scripts/loo_spread.py TABLE.parquet PERSONA

TABLE is `bev-batch evaluate --table` of one persona's trips: prints
`| persona | trips | personalized | generic | PID | MAE |`, each Wh/km error
the mean over the trips with its 95 % interval (Student's t): personalized
and generic against the trace in its recorded time (their drawn stops stand
there), the PID against the floored one, as `evaluate` compares them.
"""
import sys

from eval_table import per_trip, spread

trips = per_trip(sys.argv[1])


def mae(prof):
    return sum(r[prof][1] for r in trips.values()) / len(trips)


print(
    f"| {sys.argv[2]} | {len(trips)} | {spread(trips, 'personalized', 'recorded_time')} | {spread(trips, 'generic', 'recorded_time')} "
    f"| {spread(trips, 'pid', 'true')} | {mae('personalized'):.2f} / {mae('generic'):.2f} |"
)

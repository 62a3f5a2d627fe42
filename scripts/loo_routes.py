"""How much of each held-out persona's Wh/km error is its routes'.

    python scripts/loo_routes.py @LABEL PERSONA=TABLE… [@LABEL PERSONA=TABLE…]

Each TABLE is `bev-batch evaluate --table` of one persona's trips (the
leave-one-out scoring); @LABEL names a route set, the tables after it are
its. Every persona drives the same routes (a trip id is its route), so over
the trips all of them drove, the mean of the *other* personas' errors on a
route is that route's error as far as this persona's model has no part in
it: shared by every driver, what the map, the features, the energy model or
every driver model alike get wrong there, not what one driver's model gets
wrong about that driver. (With the persona's own error in the mean, the
correlation below would be 1/√n for errors that share nothing.)
Prints, per route set, the routes' mean error (over all personas) and per
persona its mean error, what remains of it beyond the others' on the same
routes and the correlation of its per-trip errors with theirs: a markdown
table.
"""
import statistics as st
import sys

from eval_table import errors, per_trip


sets, label = {}, None
for arg in sys.argv[1:]:
    if arg.startswith("@"):
        label = arg[1:]
        sets[label] = {}
        continue
    name, sep, path = arg.partition("=")
    if label is None or not sep:
        sys.exit(f"{arg}: expected @LABEL, then PERSONA=TABLE")
    sets[label][name] = errors(per_trip(path), "personalized", "recorded_time")
cols = []
for label, err in sets.items():
    trips = sorted(set.intersection(*(set(e) for e in err.values())))
    if len(trips) < 3:
        sys.exit(f"{label}: only {len(trips)} trips driven by every persona")
    if len(err) < 2:
        sys.exit(f"{label}: one persona has no others to compare with")
    route = [st.mean(e[t] for e in err.values()) for t in trips]
    cols.append((label, trips, route, err))
print("| held out | " + " | ".join(f"{l} ({len(t)} routes all drove; the routes' mean error {st.mean(r):+.1f} %): mean / beyond the others' / r" for l, t, r, _ in cols) + " |")
print("|---|" + "---|" * len(cols))
for p in cols[0][3]:
    cells = []
    for _, trips, _, err in cols:
        own = [err[p][t] for t in trips]
        others = [st.mean(e[t] for q, e in err.items() if q != p) for t in trips]
        beyond = [a - b for a, b in zip(own, others)]
        cells.append(f"{st.mean(own):+.1f} / {st.mean(beyond):+.1f} % / {st.correlation(own, others):.2f}")
    print(f"| {p} | " + " | ".join(cells) + " |")

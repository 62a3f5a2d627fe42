#!/usr/bin/env python3
"""Independent driver traces from Eclipse SUMO on the Helsinki network.

    python scripts/make_drivers.py --out DIR [--trips 260] [--seed 7]

Seven personas (`calm`, `normal`, `aggressive` — the shipped models' — and
`eco`, `brisk`, `cruiser`, `racer`; `--personas` picks some) drive the *same* random trips
over the same routes on a network converted from the same OSM extract the
Valhalla tiles are built from. Each persona runs in its own simulation (so
the personas never share the road), vehicles depart 25 s apart, and SUMO
writes floating-car data (FCD) as Parquet with lon/lat, speed, acceleration
and odometer every 0.5 s — the recorded trips that `bev-batch ingest` reads.

Written to DIR: `<persona>.fcd.parquet` per persona, `trips.csv` (trip id,
route edges, route length), `personas.json` (the EIDM parameter sets), and
the intermediate network (`helsinki.net.xml`), routes and SUMO logs.

Posted limits: SUMO drives a way's `maxspeed` tag where it has one, and where
it has none, the limit Valhalla gives that way's class (its `default_speed`
table, links at 0.85 of their class): the limit the route processor puts in
the features. SUMO's own defaults (tertiary 80, secondary 100, motorway
142 km/h) would make the simulated drivers obey signs the features do not
show; on the Kotka extract, where 94 % of the driven distance has no tag,
that alone put every model 24–28 % under the recorded Wh/km.

Everything is seeded (randomTrips' seed, SUMO's `--seed`), so a rerun with
the same versions reproduces the traces. Needs the `eclipse-sumo` wheel
(`scripts/setup.sh sumo`) and `osmium` (Debian's osmium-tool): netconvert
does not read `.pbf`.
"""
import argparse
import csv
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

# EIDM parameter sets (SUMO vType attributes). The Extended IDM is used
# because Krauss at 0.1 s steps jumps ±1 m/s² each step (energy +30 %).
# - accel/decel: comfortable acceleration and deceleration, m/s²
# - tau: desired time headway, s; minGap: standstill gap, m
# - speedFactor: multiplier of the lane speed limit the driver aims at
#   (speedDev: its spread between vehicles of the persona)
# - delta: IDM acceleration exponent (lower = softer approach to the target)
# - jerkmax: largest jerk, m/s³; epsilonacc/taccmax: how quickly the driver
#   reaches full acceleration from standstill; sigma: imperfection (0-1)
PERSONAS = {
    "calm": dict(accel=1.2, decel=1.8, emergencyDecel=6.0, tau=1.8, minGap=3.0, speedFactor=0.88,
                 speedDev=0.04, delta=3, jerkmax=1.5, epsilonacc=1.0, taccmax=2.5, sigma=0.1),
    "normal": dict(accel=1.9, decel=2.7, emergencyDecel=7.0, tau=1.3, minGap=2.5, speedFactor=1.0,
                   speedDev=0.05, delta=4, jerkmax=3.0, epsilonacc=0.6, taccmax=1.6, sigma=0.15),
    "aggressive": dict(accel=2.8, decel=3.8, emergencyDecel=8.0, tau=0.8, minGap=1.8, speedFactor=1.15,
                       speedDev=0.05, delta=5, jerkmax=6.0, epsilonacc=0.3, taccmax=0.9, sigma=0.2),
    # Four more, so that a generic model sees more than three drivers and a
    # persona can be left out of it (`scripts/loo.sh`): they span speed
    # factor 0.85-1.25, acceleration 1-3.5 m/s² and headway 0.8-2 s, and two
    # of them break the link between speed and acceleration (a slow driver
    # who pulls away hard, a fast one who accelerates gently).
    "eco": dict(accel=1.0, decel=1.5, emergencyDecel=6.0, tau=2.0, minGap=3.5, speedFactor=0.85,
                speedDev=0.03, delta=2, jerkmax=1.2, epsilonacc=1.2, taccmax=3.0, sigma=0.05),
    "brisk": dict(accel=3.0, decel=3.4, emergencyDecel=8.0, tau=1.5, minGap=2.2, speedFactor=0.95,
                  speedDev=0.05, delta=4, jerkmax=5.0, epsilonacc=0.4, taccmax=1.0, sigma=0.15),
    "cruiser": dict(accel=1.3, decel=2.0, emergencyDecel=7.0, tau=1.6, minGap=2.8, speedFactor=1.2,
                    speedDev=0.04, delta=3, jerkmax=2.0, epsilonacc=0.9, taccmax=2.2, sigma=0.1),
    "racer": dict(accel=3.5, decel=4.5, emergencyDecel=9.0, tau=0.9, minGap=1.5, speedFactor=1.25,
                  speedDev=0.06, delta=6, jerkmax=8.0, epsilonacc=0.2, taccmax=0.7, sigma=0.25),
}
# Valhalla's `default_speed` by road class, km/h (its lua/graph.lua; the
# `speed_limit_kph` the route processor reports for a way with no maxspeed).
VALHALLA_DEFAULT_KPH = {"motorway": 105, "trunk": 90, "primary": 75, "secondary": 60, "tertiary": 50,
                        "unclassified": 40, "residential": 35, "service": 25}
LINK_FACTOR = 0.85
FCD_PERIOD_S = 0.5
STEP_S = 0.1
DEPART_EVERY_S = 25


def sh(cmd, log, env):
    with open(log, "w") as f:
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    if r.returncode != 0:
        sys.exit(f"make_drivers: `{' '.join(cmd[:2])} …` failed (exit {r.returncode}); see {log}")


def typemap_with_valhalla_defaults(src, dst):
    """SUMO's OSM typemap with Valhalla's class defaults as the lane speeds."""
    tree = ET.parse(src)
    for t in tree.getroot().iter("type"):
        kind = t.get("id", "")
        if not kind.startswith("highway."):
            continue
        cls = kind[len("highway."):]
        base = cls[: -len("_link")] if cls.endswith("_link") else cls
        if base in VALHALLA_DEFAULT_KPH:
            kph = VALHALLA_DEFAULT_KPH[base] * (LINK_FACTOR if base != cls else 1.0)
            t.set("speed", f"{kph / 3.6:.2f}")
    tree.write(dst)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--pbf", default=os.path.join(os.environ.get("BEV_BATCH_HOME", os.path.expanduser("~/.cache/bev-batch")), "osm/Helsinki.osm.pbf"))
    ap.add_argument("--trips", type=int, default=260, help="random trips per persona (default 260)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--min-distance-m", type=float, default=500)
    ap.add_argument("--personas", nargs="+", choices=list(PERSONAS), default=list(PERSONAS),
                    help="which personas to simulate (default: all)")
    a = ap.parse_args()

    import sumo  # the eclipse-sumo wheel
    home = os.path.dirname(sumo.__file__)
    env = dict(os.environ, SUMO_HOME=home, PROJ_LIB=os.path.join(home, "data", "proj"),
               PYTHONPATH=os.path.join(home, "tools"))
    bin_ = lambda n: os.path.join(home, "bin", n)
    os.makedirs(a.out, exist_ok=True)
    p = lambda n: os.path.join(a.out, n)

    if not os.path.exists(a.pbf):
        sys.exit(f"make_drivers: {a.pbf} not found (run `just setup`)")
    if not os.path.exists(p("helsinki.osm")):
        sh(["osmium", "cat", a.pbf, "-o", p("helsinki.osm"), "--overwrite"], p("osmium.log"), env)
    # A network converted before the typemap carried Valhalla's defaults has
    # no typemap.typ.xml beside it: convert again.
    if not os.path.exists(p("helsinki.net.xml")) or not os.path.exists(p("typemap.typ.xml")):
        typemap_with_valhalla_defaults(os.path.join(home, "data/typemap/osmNetconvert.typ.xml"), p("typemap.typ.xml"))
        sh([bin_("netconvert"), "--osm-files", p("helsinki.osm"),
            "--type-files", p("typemap.typ.xml"),
            "--geometry.remove", "--ramps.guess", "--roundabouts.guess", "--junctions.join",
            "--tls.guess-signals", "--tls.discard-simple", "--tls.join",
            "--keep-edges.by-vclass", "passenger", "--remove-edges.isolated",
            "--output.street-names", "-o", p("helsinki.net.xml")], p("netconvert.log"), env)

    # Trips with routes (randomTrips validates them with duarouter), one set
    # for every persona. More are drawn than kept: some have no route.
    sh([sys.executable, os.path.join(home, "tools/randomTrips.py"), "-n", p("helsinki.net.xml"),
        "--seed", str(a.seed), "-b", "0", "-e", str(int(a.trips * 1.6) * DEPART_EVERY_S),
        "-p", str(DEPART_EVERY_S), "--min-distance", str(a.min_distance_m), "--fringe-factor", "3",
        "--vclass", "passenger", "--validate", "-r", p("routes.rou.xml"), "-o", p("trips.trips.xml")],
       p("randomTrips.log"), env)
    vehicles = ET.parse(p("routes.rou.xml")).getroot().findall("vehicle")[: a.trips]
    if len(vehicles) < a.trips:
        sys.exit(f"make_drivers: only {len(vehicles)} routable trips, {a.trips} asked")
    edge_len = {}
    for e in ET.parse(p("helsinki.net.xml")).getroot().findall("edge"):
        if e.get("function") != "internal":
            lanes = e.findall("lane")
            edge_len[e.get("id")] = float(lanes[0].get("length")) if lanes else 0.0
    with open(p("trips.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trip_id", "depart_s", "edges", "route_length_m"])
        for k, v in enumerate(vehicles):
            edges = v.find("route").get("edges")
            w.writerow([f"t{k:04d}", k * DEPART_EVERY_S, edges, round(sum(edge_len.get(x, 0) for x in edges.split()), 1)])

    for name in a.personas:
        params = PERSONAS[name]
        root = ET.Element("routes")
        vt = dict(id=name, vClass="passenger", carFollowModel="EIDM", **{k: str(v) for k, v in params.items()})
        ET.SubElement(root, "vType", vt)
        for k, v in enumerate(vehicles):
            veh = ET.SubElement(root, "vehicle", id=f"t{k:04d}", type=name, depart=str(k * DEPART_EVERY_S),
                                departSpeed="0", departPos="base", arrivalPos="max")
            ET.SubElement(veh, "route", edges=v.find("route").get("edges"))
        ET.ElementTree(root).write(p(f"{name}.rou.xml"))
        sh([bin_("sumo"), "-n", p("helsinki.net.xml"), "-r", p(f"{name}.rou.xml"), "--step-length", str(STEP_S),
            "--seed", str(a.seed), "--no-step-log", "--duration-log.statistics",
            "--fcd-output", p(f"{name}.fcd.parquet"), "--fcd-output.geo", "--device.fcd.period", str(FCD_PERIOD_S),
            "--fcd-output.attributes", "x,y,angle,speed,acceleration,odometer",
            "--time-to-teleport", "-1"], p(f"sumo-{name}.log"), env)
        print(f"make_drivers: {name}: {len(vehicles)} trips → {p(name + '.fcd.parquet')}")
    with open(p("personas.json"), "w") as f:
        json.dump({"model": "EIDM", "step_s": STEP_S, "fcd_period_s": FCD_PERIOD_S,
                   "personas": {k: PERSONAS[k] for k in a.personas},
                   "trips": len(vehicles), "seed": a.seed}, f, indent=1)


if __name__ == "__main__":
    main()

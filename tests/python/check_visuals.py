#!/usr/bin/env python3
"""Read the demo's visual outputs back with independent tools.

- recording.rrd through the matching rerun-sdk (entity paths, row counts
  against the trajectories);
- the figures' PNGs decoded with Pillow and checked not to be blank;
- report.html rendered by headless Chromium: the screenshot must show
  content and the page must log no console error (a page with a broken
  image is rendered first to prove the check can fail).

Usage: check_visuals.py BIN   (BIN = the bev-batch binary)
"""
import pathlib
import shutil
import subprocess
import sys
import tempfile
from collections import Counter

import polars as pl
from PIL import Image
from rerun.experimental import RrdReader

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(pathlib.Path(__file__).parent))
from checks import check, finish  # noqa: E402
BIN = sys.argv[1]


def not_blank(path):
    img = Image.open(path).convert("RGB")
    small = img.resize((200, 200))
    colors = len(set(small.getdata()))
    nonwhite = sum(1 for p in small.getdata() if sum(p) < 720) / 40000
    return img.size, colors, nonwhite


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-logging=stderr", "--v=0", "--hide-scrollbars"]


def render(html, png, profile):
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    r = subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--screenshot={png}",
                        "--window-size=1300,2400", f"file://{html}"], capture_output=True, text=True, timeout=120)
    console = [l for l in r.stderr.splitlines() if "CONSOLE" in l or "Failed to load resource" in l or "Uncaught" in l]
    return r.returncode, console


with tempfile.TemporaryDirectory() as out:
    r = subprocess.run([BIN, "run", str(ROOT / "pipelines/urban_vs_hilly.yaml"), "--quiet", "--out", out,
                        "--only", "urban_helsinki", "hilly_synthetic"], capture_output=True, text=True)
    check("demo run (2 routes) exits 0", r.returncode == 0, r.stdout + r.stderr)
    out = pathlib.Path(out)

    # Rerun: entity paths and row counts, read by rerun-sdk 0.36.3.
    rows = Counter()
    for chunk in RrdReader(str(out / "recording.rrd")).stream():
        rows[chunk.entity_path] += chunk.num_rows
    traj = pl.read_parquet(out / "trajectories/urban_helsinki+aggressive+leaf.parquet")
    n_pred = traj.filter(pl.col("profile") == "predicted").height
    n_pid = traj.filter(pl.col("profile") == "pid").height
    check("rrd: predicted speed rows = trajectory rows",
          rows.get("/items/urban_helsinki/aggressive/leaf/predicted/speed_mps") == n_pred, f"{rows.get('/items/urban_helsinki/aggressive/leaf/predicted/speed_mps')} vs {n_pred}")
    check("rrd: PID SOC rows = trajectory rows", rows.get("/items/urban_helsinki/calm/model3/pid/soc") == n_pid)
    items = {p for p in rows if p.startswith("/items/")}
    check("rrd: 2 routes x 2 drivers x 3 vehicles x (2 profiles x 7 series + a 3-line SOC band)",
          len(items) == 2 * 2 * 3 * (2 * 7 + 3), str(len(items)))
    grid = pl.read_parquet(out / "routes/urban_helsinki.parquet")
    check("rrd: route path as GeoPoints (every 10 m)", rows.get("/routes/urban_helsinki/path") == 1)
    check("rrd: signal annotations", rows.get("/routes/urban_helsinki/signals") == 1
          and rows.get("/routes/urban_helsinki/events", 0) == grid["traffic_signal"].sum())
    check("rrd: reference speed per metre", rows.get("/routes/urban_helsinki/v_ref_mps") == grid.height)

    # Figures: decode, right size, not blank.
    pngs = sorted((out / "figures").glob("*.png"))
    check("figures: one PNG and one SVG per item", len(pngs) == 12 and len(list((out / "figures").glob("*.svg"))) == 12)
    for p in pngs[:3]:
        size, colors, nonwhite = not_blank(p)
        check(f"figure {p.name} decodes and is not blank", size == (1200, 2060) and colors > 20 and nonwhite > 0.03,
              f"{size} colors={colors} nonwhite={nonwhite:.3f}")

    # Report in headless Chromium.
    html = out / "report.html"
    text = html.read_text()
    check("report.html: sections present", all(s in text for s in
          ["Per driver and profile", "Per vehicle and profile", "Routes compared", "All items", "hilly_synthetic",
           "Where the energy goes, by cause", "Routes: who uses more, and why", "Uncertainty (P10", "Drivers compared"]))
    comps = sorted((out / "figures/compare").glob("*.png"))
    check("comparison figures: one per route and vehicle", len(comps) == 6, str([c.name for c in comps]))
    for c in comps[:1]:
        size, colors, nonwhite = not_blank(c)
        check(f"comparison {c.name} decodes and is not blank", colors > 20 and nonwhite > 0.03, f"{size} colors={colors}")
    check("report.html: nothing fetched from the network", "http://" not in text and "https://" not in text)
    check("report.md written", "## Routes compared" in (out / "report.md").read_text())
    if not shutil.which("chromium") and not pathlib.Path("/usr/bin/chromium").exists():
        check("chromium installed (just setup installs it with apt)", False)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            broken = pathlib.Path(tmp) / "broken.html"
            broken.write_text('<html><body><img src="missing.png"><script>console.error("boom")</script></body></html>')
            _, console = render(broken, pathlib.Path(tmp) / "b.png", pathlib.Path(tmp) / "p1")
            check("chromium reports console errors of a broken page (negative control)", len(console) > 0, "no console line seen")
            shot = pathlib.Path(tmp) / "report.png"
            code, console = render(html, shot, pathlib.Path(tmp) / "p2")
            check("chromium renders report.html", code == 0 and shot.exists(), str(code))
            check("report.html logs no console error", not console, "\n".join(console[:5]))
            if shot.exists():
                size, colors, nonwhite = not_blank(shot)
                check("report screenshot shows content", colors > 50 and nonwhite > 0.05, f"colors={colors} nonwhite={nonwhite:.3f}")

finish()

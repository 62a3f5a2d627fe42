"""A GeoTIFF DEM as users have one, through the documented conversion into a
map dataset, out as route elevations: a synthetic raster in ETRS-TM35FIN
(EPSG:3067, metres, as Finnish national DEMs are) holding a tilted plane,
converted by scripts/geotiff_to_hgt.py, given to `bev-batch valhalla build
--dem` both in Valhalla's layout and as tiles side by side, and read back by
the features stage on the demo's hilly route.

Usage: check_dem.py BIN   (BIN = the bev-batch binary)
"""
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import polars as pl
import rasterio
from rasterio.transform import from_origin
from rasterio.warp import transform

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(pathlib.Path(__file__).parent))
from checks import check, finish  # noqa: E402
BIN = sys.argv[1]
HOME = pathlib.Path(os.environ.get("BEV_BATCH_HOME", pathlib.Path.home() / ".cache/bev-batch"))
PBF = HOME / "osm/Helsinki.osm.pbf"

# 6 × 5 km centred on the Helsinki extract (60.17 N, 24.94 E); the plane is
# 20 m at the raster's south-west corner, rising 1.5 % north and 0.8 % east.
(_cx,), (_cy,) = transform("EPSG:4326", "EPSG:3067", [24.94], [60.17])
X0, Y0, RES = round(_cx) - 3000.0, round(_cy) - 2500.0, 10.0


def plane(x, y):
    return 20.0 + 0.015 * (y - Y0) + 0.008 * (x - X0)


def run(*args):
    return subprocess.run([BIN, *args], capture_output=True, text=True)


with tempfile.TemporaryDirectory() as t:
    t = pathlib.Path(t)
    # 10 m pixels, the plane at pixel centres.
    w, h = 600, 500
    xs = X0 + RES * (np.arange(w) + 0.5)
    ys = Y0 + 5000 - RES * (np.arange(h) + 0.5)
    z = plane(xs[None, :], ys[:, None]).astype(np.float32)
    tif = t / "dem.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=w, height=h, count=1, dtype="float32",
                       crs="EPSG:3067", transform=from_origin(X0, Y0 + 5000, RES, RES), nodata=-9999) as dst:
        dst.write(z, 1)

    conv = subprocess.run([sys.executable, str(ROOT / "scripts/geotiff_to_hgt.py"), str(tif), str(t / "hgt")],
                          capture_output=True, text=True)
    check("geotiff_to_hgt exits 0", conv.returncode == 0, conv.stderr)
    tile = t / "hgt/N60/N60E024.hgt"
    check("one tile N60/N60E024.hgt of 3601² int16", tile.is_file() and tile.stat().st_size == 3601 * 3601 * 2,
          str(sorted(p.name for p in (t / "hgt").rglob("*"))))
    a = np.fromfile(tile, dtype=">i2").reshape(3601, 3601)
    # Samples inside the raster: the plane, to the metre rounding of .hgt.
    errs = []
    for lat, lon in [(60.165, 24.93), (60.17, 24.95), (60.18, 24.94)]:
        r, c = round((61 - lat) * 3600), round((lon - 24) * 3600)
        (x,), (y,) = transform("EPSG:4326", "EPSG:3067", [24 + c / 3600], [61 - r / 3600])
        errs.append(abs(float(a[r, c]) - plane(x, y)))
    check("tile heights are the plane within 0.6 m", max(errs) <= 0.6, str(errs))
    check("outside the raster is void (-32768)", a[0, 0] == -32768 and a[3600, 3600] == -32768)

    flat = t / "downloads"
    flat.mkdir()
    shutil.copy(tile, flat / tile.name)
    for name, dem in [("valhalla layout", t / "hgt"), ("tiles side by side", flat)]:
        out = t / f"tiles-{dem.name}"
        b = run("valhalla", "build", "--pbf", str(PBF), "--dem", str(dem), "--out", str(out))
        check(f"valhalla build --dem ({name}) exits 0", b.returncode == 0, b.stderr[-2000:])
        ds = json.loads((out / "dataset.json").read_text())
        want = dem.resolve() if dem == t / "hgt" else (out / "dem").resolve()
        check(f"dataset.json's dem ({name})", pathlib.Path(ds["dem"]) == want, f"{ds['dem']} vs {want}")
        d = t / f"run-{dem.name}"
        d.mkdir()
        shutil.copy(ROOT / "data/routes/hilly_synthetic.geojson", d / "hilly.geojson")
        (d / "p.yaml").write_text(f"""
sources:
  - {{id: r, type: geojson, path: "*.geojson"}}
vehicles:
  - {{id: leaf, preset: nissan_leaf_2016}}
valhalla:
  tiles: {out}
cache: cache
output: {{dir: out, figures: false}}
stages:
  - {{id: features, type: features}}
""")
        r = run("run", "--quiet", str(d / "p.yaml"))
        check(f"features on the converted DEM ({name}) exit 0", r.returncode == 0, r.stderr[-2000:])
        grids = [p.with_suffix(".parquet") for p in (d / "cache").glob("*.json")
                 if json.loads(p.read_text()).get("kind") == "features"]
        g = pl.read_parquet(grids[0])
        xs, ys = transform("EPSG:4326", "EPSG:3067", g["lon"].to_list(), g["lat"].to_list())
        dev = np.abs(g["elevation_raw_m"].to_numpy() - plane(np.array(xs), np.array(ys)))
        check(f"route elevations follow the plane within 1 m ({name})", dev.max() <= 1.0, f"max {dev.max():.2f} m")
        check(f"elevation_flat is false ({name})", not g["elevation_flat"].any())

finish()

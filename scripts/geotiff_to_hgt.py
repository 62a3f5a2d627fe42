"""Convert a GeoTIFF DEM (any CRS, e.g. a national lidar DEM or Copernicus
GLO-30 as distributed) into the 1° `.hgt` tiles Valhalla reads, for
`bev-batch valhalla build --dem OUT_DIR`.

    $BEV_BATCH_HOME/venv/bin/python scripts/geotiff_to_hgt.py DEM.tif OUT_DIR [--arc-seconds 1|3]

Every 1° cell the raster touches gets a tile `OUT_DIR/N60/N60E024.hgt`:
(3600/s + 1)² big-endian int16 samples in metres, row 0 at the north edge,
sample (r, c) at latitude north − r·s/3600, longitude west + c·s/3600 (SRTM's
pixel-is-point grid, shared edges between neighbours). Heights are resampled
bilinearly in EPSG:4326; samples outside the raster or on its nodata are
-32768 (SRTM's void, which Valhalla reports as no height). A cell with no
valid sample is not written.
"""
import argparse
import math
import pathlib
import sys

import numpy as np
import rasterio
from rasterio.crs import CRS
from rasterio.transform import Affine
from rasterio.warp import Resampling, reproject, transform_bounds

VOID = -32768


def tile_name(lat: int, lon: int) -> str:
    return f"{'N' if lat >= 0 else 'S'}{abs(lat):02d}{'E' if lon >= 0 else 'W'}{abs(lon):03d}.hgt"


def convert(src_path: pathlib.Path, out: pathlib.Path, arc_seconds: int) -> list[pathlib.Path]:
    n = 3600 // arc_seconds + 1
    step = arc_seconds / 3600.0
    written = []
    with rasterio.open(src_path) as src:
        if src.crs is None:
            raise SystemExit(f"{src_path}: no coordinate reference system in the file (a GeoTIFF DEM needs one)")
        west, south, east, north = transform_bounds(src.crs, CRS.from_epsg(4326), *src.bounds, densify_pts=21)
        band = src.read(1, masked=False).astype(np.float32)
        nodata = src.nodata
        for lat in range(math.floor(south), math.ceil(north)):
            for lon in range(math.floor(west), math.ceil(east)):
                dst = np.full((n, n), np.nan, dtype=np.float32)
                # Area pixels centred on the SRTM sample points.
                transform = Affine(step, 0, lon - step / 2, 0, -step, lat + 1 + step / 2)
                reproject(band, dst, src_transform=src.transform, src_crs=src.crs, src_nodata=nodata,
                          dst_transform=transform, dst_crs=CRS.from_epsg(4326), dst_nodata=np.nan,
                          resampling=Resampling.bilinear)
                valid = np.isfinite(dst)
                if not valid.any():
                    continue
                hgt = np.where(valid, np.clip(np.rint(dst), -32767, 32767), VOID).astype(">i2")
                path = out / tile_name(lat, lon)[:3] / tile_name(lat, lon)
                path.parent.mkdir(parents=True, exist_ok=True)
                hgt.tofile(path)
                written.append(path)
                print(f"{path}: {valid.mean():.1%} of samples from {src_path.name}", file=sys.stderr)
    return written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("geotiff", type=pathlib.Path)
    ap.add_argument("out_dir", type=pathlib.Path)
    ap.add_argument("--arc-seconds", type=int, choices=[1, 3], default=1)
    a = ap.parse_args()
    if not a.geotiff.is_file():
        raise SystemExit(f"{a.geotiff}: no such file")
    if not convert(a.geotiff, a.out_dir, a.arc_seconds):
        raise SystemExit(f"{a.geotiff}: no valid height in any 1° cell it covers")


if __name__ == "__main__":
    main()

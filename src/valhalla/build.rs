//! Tile builds with `valhalla_build_tiles`, recorded in `dataset.json`.
//!
//! The dataset identity (a hash of the Valhalla version, the PBF's and DEM's
//! content and the build settings) is part of every feature-cache key, so
//! features computed on other map data are never served as these.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use super::{binary, server, ValhallaError, VERSION};
use crate::digest::sha256_hex;

/// What a tile dir was built from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    pub dataset_id: String,
    pub valhalla_version: String,
    pub pbf: String,
    pub pbf_sha256: String,
    /// DEM directory used for grades and `/height` (absolute), if any.
    pub dem: Option<PathBuf>,
    pub dem_sha256: Option<String>,
}

pub const DATASET_FILE: &str = "dataset.json";

fn io(what: &Path) -> impl FnOnce(std::io::Error) -> ValhallaError + '_ {
    move |source| ValhallaError::Io { what: what.display().to_string(), source }
}

/// Every file under `dir` (recursively) whose name ends in `.hgt` (any
/// case), sorted.
fn hgt_files(dir: &Path) -> Result<Vec<PathBuf>, ValhallaError> {
    let mut files = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(io(&d))? {
            let p = e.map_err(io(&d))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("hgt")) {
                files.push(p);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// SHA-256 over the `.hgt` files of a DEM dir (sorted by relative path).
pub fn hash_dem(dir: &Path) -> Result<String, ValhallaError> {
    let files = hgt_files(dir)?;
    let mut acc = String::new();
    for f in &files {
        let bytes = std::fs::read(f).map_err(io(f))?;
        acc.push_str(&format!("{}:{};", f.strip_prefix(dir).unwrap_or(f).display(), sha256_hex(&bytes)));
    }
    Ok(sha256_hex(acc.as_bytes()))
}

/// Bytes of an SRTM1 / Copernicus GLO-30 tile (3601², 1″) and an SRTM3 tile
/// (1201², 3″): big-endian i16, the two sizes Valhalla reads.
const HGT_SIZES: [(u64, &str); 2] = [(3601 * 3601 * 2, "3601×3601 (1″)"), (1201 * 1201 * 2, "1201×1201 (3″)")];

/// The 1° band directory Valhalla looks a tile up in (`N60` for
/// `N60E024.hgt`), if `name` is a tile name.
fn hgt_band(name: &str) -> Option<&str> {
    let b = name.as_bytes();
    let ok = b.len() == 11
        && matches!(b[0], b'N' | b'S')
        && b[1..3].iter().all(u8::is_ascii_digit)
        && matches!(b[3], b'E' | b'W')
        && b[4..7].iter().all(u8::is_ascii_digit)
        && &name[7..] == ".hgt";
    ok.then(|| &name[..3])
}

/// Check a DEM dir's `.hgt` tiles and return the dir Valhalla should read:
/// `dir` itself when the tiles are in Valhalla's layout (`N60/N60E024.hgt`),
/// else `out/dem` with each tile linked (or copied) into that layout — tiles
/// as downloaded sit side by side in one folder. A file that is not a tile
/// by name or size is an error naming it and what was expected.
pub fn prepare_dem(dir: &Path, out: &Path) -> Result<PathBuf, ValhallaError> {
    let bad = |path: &Path, message: String| ValhallaError::BadDem { path: path.to_path_buf(), message };
    let mut tiles = Vec::new();
    for p in hgt_files(dir)? {
        let found = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        // Valhalla looks tiles up by exact upper-case name (`n60e024.hgt` too is a tile).
        let name = format!("{}.hgt", found[..found.len() - 4].to_ascii_uppercase());
        let band = hgt_band(&name).ok_or_else(|| {
            bad(&p, format!("`{found}` is not a 1° tile name: expected N|S + 2-digit latitude + E|W + 3-digit longitude of its south-west corner, `.hgt` (e.g. N60E024.hgt)"))
        })?;
        let len = std::fs::metadata(&p).map_err(io(&p))?.len();
        if !HGT_SIZES.iter().any(|(n, _)| *n == len) {
            return Err(bad(
                &p,
                format!(
                    "{len} bytes: expected an SRTM or Copernicus tile of big-endian int16, {} ({} bytes) or {} ({} bytes)",
                    HGT_SIZES[0].1, HGT_SIZES[0].0, HGT_SIZES[1].1, HGT_SIZES[1].0
                ),
            ));
        }
        let in_layout = found == name
            && p.parent().and_then(|d| d.file_name()).is_some_and(|d| d == band)
            && p.parent().and_then(Path::parent) == Some(dir);
        tiles.push((p, band.to_string(), name, in_layout));
    }
    if tiles.is_empty() {
        return Err(bad(dir, "no `.hgt` tiles in it (SRTM or Copernicus 1° tiles named like N60E024.hgt; see docs/route-features.md, \"Elevation\", for converting a GeoTIFF)".into()));
    }
    if tiles.iter().all(|t| t.3) {
        return Ok(dir.to_path_buf());
    }
    let laid = out.join("dem");
    let _ = std::fs::remove_dir_all(&laid);
    for (p, band, name, _) in &tiles {
        let d = laid.join(band);
        std::fs::create_dir_all(&d).map_err(io(&d))?;
        let to = d.join(name);
        if to.exists() {
            return Err(bad(p, format!("a second copy of tile {name} (each 1° tile once)")));
        }
        let src = p.canonicalize().unwrap_or_else(|_| p.clone());
        std::fs::hard_link(&src, &to).or_else(|_| std::fs::copy(&src, &to).map(|_| ())).map_err(io(&to))?;
    }
    tracing::info!("{} DEM tile(s) from {} laid out for Valhalla in {}", tiles.len(), dir.display(), laid.display());
    Ok(laid.canonicalize().unwrap_or(laid))
}

/// Read `dataset.json` of a tile dir.
pub fn read_dataset(tiles: &Path) -> Result<Dataset, ValhallaError> {
    let p = tiles.join(DATASET_FILE);
    let text = std::fs::read_to_string(&p).map_err(io(&p))?;
    serde_json::from_str(&text).map_err(|e| ValhallaError::BadResponse { endpoint: p.display().to_string(), message: e.to_string() })
}

/// Build tiles for `pbf` (grades from `dem` if given, see [`prepare_dem`])
/// into `out`. Skips the build when `out/dataset.json` says it was made from
/// the same inputs.
pub fn build_tiles(pbf: &Path, dem: Option<&Path>, out: &Path) -> Result<Dataset, ValhallaError> {
    let pbf_bytes = std::fs::read(pbf).map_err(io(pbf))?;
    let pbf_sha = sha256_hex(&pbf_bytes);
    std::fs::create_dir_all(out).map_err(io(out))?;
    let dem = dem.map(|d| d.canonicalize().unwrap_or_else(|_| d.to_path_buf()));
    let dem = dem.map(|d| prepare_dem(&d, out)).transpose()?;
    let dem_sha = dem.as_deref().map(hash_dem).transpose()?;
    let id_src = format!("valhalla {VERSION}|pbf {pbf_sha}|dem {}|use_admin_db false", dem_sha.as_deref().unwrap_or("none"));
    let ds = Dataset {
        dataset_id: sha256_hex(id_src.as_bytes())[..16].to_string(),
        valhalla_version: VERSION.into(),
        pbf: pbf.display().to_string(),
        pbf_sha256: pbf_sha,
        dem: dem.clone(),
        dem_sha256: dem_sha,
    };
    if let Ok(prev) = read_dataset(out) {
        if prev.dataset_id == ds.dataset_id && out.join("tiles").is_dir() {
            tracing::info!("tiles in {} are up to date ({})", out.display(), ds.dataset_id);
            return Ok(prev);
        }
    }
    let tiles = out.join("tiles");
    let _ = std::fs::remove_dir_all(&tiles);
    std::fs::create_dir_all(&tiles).map_err(io(&tiles))?;
    let cfg = server::config(&tiles, dem.as_deref(), "tcp://127.0.0.1:0", "/tmp/bev-batch-build");
    let cfg_path = out.join("valhalla-build.json");
    std::fs::write(&cfg_path, serde_json::to_vec_pretty(&cfg).unwrap_or_default()).map_err(io(&cfg_path))?;
    let bin = binary("valhalla_build_tiles")?;
    let output = Command::new(&bin).arg("-c").arg(&cfg_path).arg(pbf).output().map_err(io(&bin))?;
    if !output.status.success() {
        let mut log = String::from_utf8_lossy(&output.stdout).to_string();
        log.push_str(&String::from_utf8_lossy(&output.stderr));
        let lines: Vec<&str> = log.lines().collect();
        return Err(ValhallaError::BuildFailed {
            status: output.status.to_string(),
            log: lines[lines.len().saturating_sub(15)..].join("\n"),
        });
    }
    let p = out.join(DATASET_FILE);
    std::fs::write(&p, serde_json::to_vec_pretty(&ds).unwrap_or_default()).map_err(io(&p))?;
    Ok(ds)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(path: &Path, bytes: u64) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::File::create(path).unwrap().set_len(bytes).unwrap();
    }

    #[test]
    fn dem_tiles_side_by_side_are_laid_out_and_bad_ones_named() {
        let t = tempfile::tempdir().unwrap();
        let (dl, out) = (t.path().join("downloads"), t.path().join("out"));
        tile(&dl.join("N60E024.hgt"), 3601 * 3601 * 2);
        tile(&dl.join("more/s01w001.hgt"), 1201 * 1201 * 2);
        let laid = prepare_dem(&dl, &out).unwrap();
        assert!(laid.join("N60/N60E024.hgt").is_file() && laid.join("S01/S01W001.hgt").is_file());
        // Already in Valhalla's layout: used where it is.
        assert_eq!(prepare_dem(&laid, &t.path().join("out2")).unwrap(), laid);

        tile(&dl.join("N60E025.hgt"), 1000);
        let e = prepare_dem(&dl, &out).unwrap_err().to_string();
        assert!(e.contains("N60E025.hgt") && e.contains("1000 bytes") && e.contains("3601×3601"), "{e}");
        std::fs::remove_file(dl.join("N60E025.hgt")).unwrap();
        tile(&dl.join("helsinki.hgt"), 3601 * 3601 * 2);
        let e = prepare_dem(&dl, &out).unwrap_err().to_string();
        assert!(e.contains("helsinki.hgt") && e.contains("e.g. N60E024.hgt"), "{e}");
        let empty = t.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        assert!(prepare_dem(&empty, &out).unwrap_err().to_string().contains("no `.hgt` tiles"));
    }
}

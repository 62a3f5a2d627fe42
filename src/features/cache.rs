//! Content-keyed Parquet cache for route features and routed geometries.
//!
//! An entry is `<dir>/<key>.parquet` plus a `<key>.json` sidecar holding the
//! key's inputs (kind, schema version, dataset identity, parameters, the
//! geometry's SHA-256) and the SHA-256 of the Parquet bytes. On read, the key
//! is recomputed from the sidecar and must equal the one asked for, and the
//! data must hash to the sidecar's checksum: a renamed, swapped, truncated or
//! bit-flipped file is never served (for this route or another) but is
//! reported and recomputed. The engine computes each route once
//! (route-phase stages), so no locking is needed; a lock held across polars
//! calls would deadlock under rayon work stealing.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use polars::prelude::*;
use serde::{Deserialize, Serialize};

use crate::digest::sha256_hex;
use crate::files::write_atomic;
use crate::output::OutputError;

/// Bump when the feature columns or their derivation change.
pub const FEATURE_SCHEMA: &str = "features-v1";

/// What an entry is computed from; its hash is the key.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EntryKey {
    pub kind: String,
    pub schema: String,
    pub dataset: String,
    pub params: String,
    /// SHA-256 of the geometry's (lat, lon) f64 little-endian bytes.
    pub geometry_sha256: String,
}

impl EntryKey {
    pub fn new(kind: &str, dataset: &str, params: &str, geometry: &[(f64, f64)]) -> EntryKey {
        let mut bytes = Vec::with_capacity(geometry.len() * 16);
        for (lat, lon) in geometry {
            bytes.extend_from_slice(&lat.to_le_bytes());
            bytes.extend_from_slice(&lon.to_le_bytes());
        }
        EntryKey {
            kind: kind.into(),
            schema: FEATURE_SCHEMA.into(),
            dataset: dataset.into(),
            params: params.into(),
            geometry_sha256: sha256_hex(&bytes),
        }
    }

    pub fn key(&self) -> String {
        let EntryKey { kind, schema, dataset, params, geometry_sha256 } = self;
        sha256_hex(format!("{kind}|{schema}|{dataset}|{params}|{geometry_sha256}").as_bytes())
    }
}

/// The sidecar `<key>.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Sidecar {
    key: String,
    #[serde(flatten)]
    inputs: EntryKey,
    data_sha256: String,
    data_bytes: u64,
    route_hint: String,
}

/// Why an entry was not served.
#[derive(Debug, PartialEq, Eq)]
pub enum Miss {
    Absent,
    /// Present but not trustworthy; the reason is logged and the entry recomputed.
    Invalid(String),
}

pub struct FeatureCache {
    dir: PathBuf,
}

/// The key of an entry.
pub fn key(kind: &str, dataset: &str, params: &str, geometry: &[(f64, f64)]) -> String {
    EntryKey::new(kind, dataset, params, geometry).key()
}

impl FeatureCache {
    pub fn new(dir: &Path) -> FeatureCache {
        FeatureCache { dir: dir.to_path_buf() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn paths(&self, key: &str) -> (PathBuf, PathBuf) {
        (self.dir.join(format!("{key}.parquet")), self.dir.join(format!("{key}.json")))
    }

    /// Is there an entry whose sidecar names `key` (data not yet verified)?
    pub fn contains(&self, key: &str) -> bool {
        let (data, meta) = self.paths(key);
        data.is_file() && read_sidecar(&meta).is_ok_and(|m| m.key == key && m.inputs.key() == key)
    }

    /// The entry, if present and verified against its key and checksum. An
    /// entry that fails verification is logged and treated as a miss.
    pub fn get(&self, key: &str) -> Option<DataFrame> {
        match self.lookup(key) {
            Ok(df) => Some(df),
            Err(Miss::Absent) => None,
            Err(Miss::Invalid(why)) => {
                tracing::warn!("cache entry {key} rejected ({why}); recomputing it");
                None
            }
        }
    }

    /// [`get`](Self::get) with the reason for a miss.
    pub fn lookup(&self, key: &str) -> Result<DataFrame, Miss> {
        let (data, mpath) = self.paths(key);
        if !mpath.exists() && !data.exists() {
            return Err(Miss::Absent);
        }
        let m = read_sidecar(&mpath).map_err(Miss::Invalid)?;
        if m.key != key {
            return Err(Miss::Invalid(format!("{} names key {}", mpath.display(), m.key)));
        }
        let recomputed = m.inputs.key();
        if recomputed != key {
            return Err(Miss::Invalid(format!("{}: its inputs hash to {recomputed}, not to its name", mpath.display())));
        }
        let bytes = std::fs::read(&data).map_err(|e| Miss::Invalid(format!("{}: {e}", data.display())))?;
        let sha = sha256_hex(&bytes);
        if bytes.len() as u64 != m.data_bytes || sha != m.data_sha256 {
            return Err(Miss::Invalid(format!(
                "{}: checksum mismatch ({} bytes, SHA-256 {}…; the sidecar expects {} bytes, {}…)",
                data.display(),
                bytes.len(),
                &sha[..12],
                m.data_bytes,
                m.data_sha256.get(..12).unwrap_or(&m.data_sha256)
            )));
        }
        ParquetReader::new(Cursor::new(bytes)).finish().map_err(|e| Miss::Invalid(format!("{}: unreadable Parquet: {e}", data.display())))
    }

    /// Store `df` under `k` (data first, then the sidecar that vouches for it).
    pub fn put(&self, k: &EntryKey, route_hint: &str, df: &mut DataFrame) -> Result<String, OutputError> {
        let key = k.key();
        let (data, mpath) = self.paths(&key);
        let mut bytes = Vec::new();
        ParquetWriter::new(&mut bytes)
            .with_compression(ParquetCompression::Zstd(None))
            .finish(df)
            .map_err(|source| OutputError::Polars { path: data.clone(), source })?;
        let side = Sidecar {
            key: key.clone(),
            inputs: k.clone(),
            data_sha256: sha256_hex(&bytes),
            data_bytes: bytes.len() as u64,
            route_hint: route_hint.into(),
        };
        write_bytes(&data, &bytes)?;
        let text = serde_json::to_string_pretty(&side).unwrap_or_default();
        write_bytes(&mpath, text.as_bytes())?;
        Ok(key)
    }
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    write_atomic(path, |f| {
        use std::io::Write;
        f.write_all(bytes).map_err(|source| OutputError::Io { path: path.to_path_buf(), source })
    })
}

fn read_sidecar(p: &Path) -> Result<Sidecar, String> {
    let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: not a cache sidecar: {e}", p.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(x: f64) -> DataFrame {
        DataFrame::new(3, vec![Column::new("lat".into(), vec![x, x + 1.0, x + 2.0])]).unwrap()
    }

    #[test]
    fn verified_round_trip_and_every_kind_of_damage_is_a_miss() {
        let dir = tempfile::tempdir().unwrap();
        let c = FeatureCache::new(dir.path());
        let ka = EntryKey::new("features", "ds", "p", &[(60.0, 24.0), (60.1, 24.1)]);
        let kb = EntryKey::new("features", "ds", "p", &[(60.0, 24.0), (60.2, 24.1)]);
        let a = c.put(&ka, "a", &mut frame(1.0)).unwrap();
        let b = c.put(&kb, "b", &mut frame(5.0)).unwrap();
        assert_eq!(a, ka.key());
        assert!(c.get(&a).unwrap().equals(&frame(1.0)));
        assert_eq!(c.lookup("0000").unwrap_err(), Miss::Absent);

        // B's data under A's name: checksum mismatch.
        let (da, ma) = c.paths(&a);
        let (db, mb) = c.paths(&b);
        let saved = std::fs::read(&da).unwrap();
        std::fs::copy(&db, &da).unwrap();
        assert!(matches!(c.lookup(&a), Err(Miss::Invalid(m)) if m.contains("checksum")));
        // One flipped bit.
        let mut flipped = saved.clone();
        flipped[saved.len() / 2] ^= 1;
        std::fs::write(&da, &flipped).unwrap();
        assert!(matches!(c.lookup(&a), Err(Miss::Invalid(m)) if m.contains("checksum")));
        // Truncated.
        std::fs::write(&da, &saved[..saved.len() - 10]).unwrap();
        assert!(c.get(&a).is_none());
        std::fs::write(&da, &saved).unwrap();
        assert!(c.get(&a).is_some());
        // B's whole entry renamed to A: the sidecar's inputs hash to B.
        std::fs::copy(&db, &da).unwrap();
        let side = std::fs::read_to_string(&mb).unwrap().replace(&b, &a);
        std::fs::write(&ma, side).unwrap();
        assert!(matches!(c.lookup(&a), Err(Miss::Invalid(m)) if m.contains("hash to")));
        assert!(!c.contains(&a));
        // Garbage sidecar.
        std::fs::write(&ma, "{").unwrap();
        assert!(matches!(c.lookup(&a), Err(Miss::Invalid(m)) if m.contains("not a cache sidecar")));
        // Recomputed in place, it is served again.
        c.put(&ka, "a", &mut frame(1.0)).unwrap();
        assert!(c.get(&a).unwrap().equals(&frame(1.0)));
    }
}

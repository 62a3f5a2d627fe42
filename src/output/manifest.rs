//! `manifest.json`: what a run read (with content hashes), what it was, how long
//! each stage took. Enough to tell whether two output dirs are comparable.

use std::path::Path;

use serde::Serialize;
use sha2::{Digest, Sha256};

use super::{write_atomic, OutputError};

#[derive(Clone, Debug, Serialize)]
pub struct Manifest {
    pub tool: &'static str,
    pub version: &'static str,
    pub pipeline: String,
    pub pipeline_file: String,
    pub started_unix_s: u64,
    pub wall_s: f64,
    pub jobs: usize,
    pub only: Vec<String>,
    /// Which shard of the plan this run computed (`--shard I/N`).
    pub shard: Option<ShardEntry>,
    pub items_total: usize,
    pub items_ok: usize,
    pub items_failed: usize,
    /// Items reused from the journal of an earlier run into this directory.
    pub items_reused: usize,
    pub valhalla_requests: u64,
    /// Restarts of the Valhalla server this run started, after it died.
    pub valhalla_restarts: u32,
    /// Where the features' elevations came from: `dem`, or `flat` (no DEM:
    /// grade 0 everywhere); absent without a features stage.
    pub elevation: Option<&'static str>,
    pub inputs: Vec<InputHash>,
    pub vehicles: Vec<VehicleEntry>,
    pub drivers: Vec<DriverEntry>,
    pub stages: Vec<StageTiming>,
    /// Batched driver-model inference, when the pipeline has a driver stage.
    pub inference: Option<InferenceEntry>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct ShardEntry {
    pub index: usize,
    pub count: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct DriverEntry {
    pub id: String,
    pub model: Option<String>,
    pub model_sha256: Option<String>,
    /// `analytic`, `learned`, … (the model's `bev_batch.kind`).
    pub kind: Option<String>,
    /// The engine that ran it: `native` or `ort`.
    pub runtime: Option<String>,
    pub training: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct InferenceEntry {
    pub windows: u64,
    pub calls: u64,
    pub intra_op_threads: usize,
    /// Inside ONNX Runtime, summed over drivers (which run side by side).
    pub model_s: f64,
    /// Wall time during which some model call was running.
    pub model_wall_s: f64,
    pub prep_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct InputHash {
    pub role: String,
    pub path: String,
    pub sha256: String,
    pub bytes: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct VehicleEntry {
    pub id: String,
    pub origin: String,
    /// Hash of the resolved parameters (after `set:` overrides).
    pub params_sha256: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct StageTiming {
    pub id: String,
    #[serde(rename = "type")]
    pub type_name: String,
    /// Summed over items and workers (CPU-side time, not wall time).
    pub busy_s: f64,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn hash_file(role: &str, path: &Path) -> Result<InputHash, OutputError> {
    let bytes = std::fs::read(path).map_err(|source| OutputError::Io { path: path.to_path_buf(), source })?;
    Ok(InputHash {
        role: role.to_string(),
        path: path.display().to_string(),
        sha256: sha256_hex(&bytes),
        bytes: bytes.len() as u64,
    })
}

pub fn write(path: &Path, m: &Manifest) -> Result<(), OutputError> {
    let text = serde_json::to_string_pretty(m).expect("manifest serializes");
    write_atomic(path, |f| {
        use std::io::Write;
        f.write_all(text.as_bytes()).map_err(|source| OutputError::Io { path: path.to_path_buf(), source })
    })
}

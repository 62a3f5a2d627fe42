//! A trained network as an ONNX file in the driver-model contract, and back
//! (for `--init` fine-tuning from a shipped model and `--resume`).
//!
//! The graph itself — ONNX's own `LSTM` op at opset 17, a symbolic batch
//! dimension — is written and recognised by `bev_nn::onnx`; this module adds
//! the file handling and the `bev_batch.*` metadata.

use std::collections::BTreeMap;
use std::path::Path;

use bev_nn::DriverNet;

pub use bev_nn::onnx::OPSET;

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
}

/// The ONNX model of `net` with `meta` (the `bev_batch.*` keys) for windows
/// of `past_steps` and `future_steps` rows.
pub fn to_onnx(net: &DriverNet, past_steps: usize, future_steps: usize, meta: &BTreeMap<String, String>) -> bev_nn::proto::ModelProto {
    bev_nn::onnx::to_model(net, past_steps, future_steps, meta)
}

pub fn write(path: &Path, m: &bev_nn::proto::ModelProto) -> Result<(), ExportError> {
    let bytes = bev_nn::proto::encode(m);
    crate::output::write_atomic(path, |f| {
        use std::io::Write;
        f.write_all(&bytes).map_err(|e| crate::output::OutputError::Io { path: path.into(), source: e })
    })
    .map_err(|e| ExportError::Io { path: path.display().to_string(), message: e.to_string() })
}

/// Set `key` to `value` in the metadata of a model written by `bev-batch
/// train` (its graph is rewritten as it was read; a model of another origin
/// is refused, since only the parts of ONNX the trainer writes are kept).
pub fn set_metadata(path: &Path, key: &str, value: &str) -> Result<(), ExportError> {
    let mut m = read_model(path)?;
    bev_nn::onnx::import(&m).map_err(|message| ExportError::Format {
        path: path.display().to_string(),
        message: format!("{message}: only a model written by `bev-batch train` can be annotated"),
    })?;
    match m.metadata_props.iter_mut().find(|e| e.key == key) {
        Some(e) => e.value = value.to_string(),
        None => m.metadata_props.push(bev_nn::proto::StringStringEntryProto { key: key.to_string(), value: value.to_string() }),
    }
    write(path, &m)
}

/// Remove `key` from the metadata of a model written by `bev-batch train`
/// (a value learned again from data that no longer supports it).
pub fn remove_metadata(path: &Path, key: &str) -> Result<(), ExportError> {
    let mut m = read_model(path)?;
    if m.metadata_props.iter().any(|e| e.key == key) {
        m.metadata_props.retain(|e| e.key != key);
        write(path, &m)?;
    }
    Ok(())
}

/// The metadata of an ONNX file.
pub fn metadata(path: &Path) -> Result<BTreeMap<String, String>, ExportError> {
    let m = read_model(path)?;
    Ok(m.metadata_props.iter().map(|e| (e.key.clone(), e.value.clone())).collect())
}

fn read_model(path: &Path) -> Result<bev_nn::proto::ModelProto, ExportError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ExportError::Io { path: p.clone(), message: e.to_string() })?;
    bev_nn::proto::decode(&bytes).map_err(|e| ExportError::Format { path: p, message: format!("not an ONNX model: {e}") })
}

/// The network of a model of the paper's architecture family (weights only;
/// the caller checks the contract). A model of another architecture — an
/// analytic persona, say — is refused with what differs.
pub fn from_onnx(path: &Path) -> Result<DriverNet, ExportError> {
    let m = read_model(path)?;
    bev_nn::onnx::import(&m).map(|i| i.net).map_err(|message| ExportError::Format {
        path: path.display().to_string(),
        message: format!("{message}: not a model written by `bev-batch train`"),
    })
}

//! Loading a driver model and running batches through it, on one of two
//! engines ([`Runtime`]):
//!
//! - **native** (`bev-nn`): a model whose graph is the paper's architecture
//!   family — recognised node by node from the ONNX graph, weights read from
//!   its initializers — runs on our fused LSTM kernels, parallel over
//!   windows on the rayon pool;
//! - **ort**: any other model that meets the contract runs on ONNX Runtime,
//!   loaded at run time (`ort` with `load-dynamic`) from the library `just
//!   setup` unpacks from the onnxruntime wheel, or from `ORT_DYLIB_PATH`.
//!   ONNX Runtime stays the reference the native engine is tested against.
//!
//! `auto` (the default) takes native when the graph is recognised. One
//! [`DriverModel`] per driver is built before any route runs and shared by
//! every worker; a model whose inputs, outputs or metadata break the
//! contract is refused there, with its file name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use serde::Deserialize;

use super::contract::Contract;
use super::DriverError;

/// The ONNX Runtime release `just setup` fetches.
pub const ORT_VERSION: &str = "1.31.1";

/// Where the ONNX Runtime library is looked for: `ORT_DYLIB_PATH`, else the
/// copy `just setup` puts under `$BEV_BATCH_HOME` (default `~/.cache/bev-batch`).
pub fn library_path() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return PathBuf::from(p);
    }
    let home = std::env::var_os("BEV_BATCH_HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache").join("bev-batch"));
    home.join(format!("onnxruntime-{ORT_VERSION}")).join(format!("libonnxruntime.so.{ORT_VERSION}"))
}

static ENV: OnceLock<Result<Environment, String>> = OnceLock::new();

/// The process-wide ONNX Runtime environment (loaded once).
pub fn environment() -> Result<&'static Environment, DriverError> {
    ENV.get_or_init(|| {
        let lib = library_path();
        if !lib.is_file() {
            return Err(format!("ONNX Runtime library not found at {} (run `just setup`, or set ORT_DYLIB_PATH)", lib.display()));
        }
        let builder = ort::init_from(&lib).map_err(|e| format!("loading ONNX Runtime from {}: {e}", lib.display()))?;
        // ONNX Runtime's own log goes to `tracing` (RUST_LOG=debug shows
        // it): its errors reach the user through our error for the model or
        // window, so they are not also printed raw to stderr.
        let logger: ort::logging::LoggerFunction =
            std::sync::Arc::new(|level: ort::logging::LogLevel, _cat: &str, _id: &str, at: &str, message: &str| {
                if level >= ort::logging::LogLevel::Warning {
                    tracing::debug!(target: "onnxruntime", "{level:?} at {at}: {message}");
                }
            });
        builder.with_name("bev-batch").with_logger(logger).build().map_err(|e| format!("starting ONNX Runtime: {e}"))
    })
    .as_ref()
    .map_err(|e| DriverError::Runtime(e.clone()))
}

/// Which engine runs a driver model (`driver` stage, `runtime:`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Runtime {
    /// Native when the graph is the paper's architecture family, else ONNX Runtime.
    #[default]
    Auto,
    /// The native kernels; a model they cannot run is an error.
    Native,
    /// ONNX Runtime for every model.
    Ort,
}

impl Runtime {
    pub fn name(self) -> &'static str {
        match self {
            Runtime::Auto => "auto",
            Runtime::Native => "native",
            Runtime::Ort => "ort",
        }
    }
}

/// Windows per native task (see [`bev_nn::net::PREDICT_CHUNK`]).
pub const NATIVE_CHUNK: usize = bev_nn::net::PREDICT_CHUNK;

enum Engine {
    /// `Session::run` takes `&mut self`; batches of one model run one at a
    /// time (each already uses every intra-op thread).
    Ort(Mutex<Session>),
    Native(Box<bev_nn::DriverNet>),
}

/// One driver's model: its contract and the engine that runs it.
pub struct DriverModel {
    pub path: PathBuf,
    pub contract: Contract,
    pub sha256: String,
    engine: Engine,
}

impl std::fmt::Debug for DriverModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DriverModel")
            .field("path", &self.path)
            .field("driver", &self.contract.driver_id)
            .field("runtime", &self.runtime())
            .finish()
    }
}

fn dims(vt: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    Some((vt.tensor_type()?, vt.tensor_shape()?.iter().copied().collect()))
}

/// `[-1 or want…]` as text for error messages.
fn shape_text(want: &[Option<i64>]) -> String {
    let d: Vec<String> = want.iter().map(|w| w.map_or("N".to_string(), |v| v.to_string())).collect();
    format!("({})", d.join(", "))
}

/// Check a declared shape against the contract: `None` = must be dynamic.
fn check_shape(what: &str, vt: &ValueType, want: &[Option<i64>], errs: &mut Vec<String>) {
    let Some((ty, shape)) = dims(vt) else {
        errs.push(format!("{what}: expected a float32 tensor {}", shape_text(want)));
        return;
    };
    if ty != TensorElementType::Float32 {
        errs.push(format!("{what}: expected float32, found {ty:?}"));
    }
    let ok = shape.len() == want.len()
        && shape.iter().zip(want).all(|(&d, w)| match w {
            None => d < 0,
            Some(v) => d < 0 || d == *v,
        });
    if !ok {
        errs.push(format!("{what}: expected shape {} (N = a dynamic batch dimension), found {:?} (-1 = dynamic)", shape_text(want), shape));
    }
}

impl DriverModel {
    /// Load and check a model with the `auto` runtime; `intra_threads` ONNX
    /// Runtime threads per call when it runs there.
    pub fn load(path: &Path, intra_threads: usize) -> Result<DriverModel, DriverError> {
        DriverModel::load_with(path, intra_threads, Runtime::Auto)
    }

    /// Load and check a model on the given runtime.
    pub fn load_with(path: &Path, intra_threads: usize, runtime: Runtime) -> Result<DriverModel, DriverError> {
        let load = |message: String| DriverError::Load { path: path.to_path_buf(), message };
        let bytes = std::fs::read(path).map_err(|e| load(format!("cannot read: {e}")))?;
        if bytes.is_empty() {
            return Err(load("the file is empty (0 bytes); expected an ONNX model".into()));
        }
        let sha256 = crate::digest::sha256_hex(&bytes);
        let model = match runtime {
            Runtime::Ort => DriverModel::load_ort(path, &bytes, sha256, intra_threads)?,
            Runtime::Native | Runtime::Auto => match DriverModel::load_native(path, &bytes, &sha256) {
                Ok(m) => m,
                Err(NativeRefusal::Contract(e)) => return Err(e),
                Err(NativeRefusal::NotFamily(why)) if runtime == Runtime::Native => {
                    return Err(load(format!("runtime `native` cannot run it: {why} (use `runtime: ort` or `auto`)")))
                }
                Err(NativeRefusal::NotFamily(_)) => DriverModel::load_ort(path, &bytes, sha256, intra_threads)?,
            },
        };
        // A dry run catches graphs whose declared shapes do not hold.
        let c = &model.contract;
        let past = vec![0f32; 2 * (c.past_m + 1) * c.n_past()];
        let future = vec![0f32; 2 * c.future_m * c.n_road()];
        model.predict(&past, &future, 2).map_err(|e| load(format!("trial run on zeros failed: {e}")))?;
        Ok(model)
    }

    /// The engine this model runs on (`native` or `ort`).
    pub fn runtime(&self) -> Runtime {
        match self.engine {
            Engine::Ort(_) => Runtime::Ort,
            Engine::Native(_) => Runtime::Native,
        }
    }

    /// The native network, when the model runs natively.
    pub fn native(&self) -> Option<&bev_nn::DriverNet> {
        match &self.engine {
            Engine::Native(n) => Some(n),
            Engine::Ort(_) => None,
        }
    }

    /// The model on the native kernels, if its graph is of the family; the
    /// contract is read from the file's metadata, as ONNX Runtime would.
    fn load_native(path: &Path, bytes: &[u8], sha256: &str) -> Result<DriverModel, NativeRefusal> {
        let not = |why: String| NativeRefusal::NotFamily(why);
        let m = bev_nn::proto::decode(bytes).map_err(|e| not(format!("not an ONNX protobuf ({e})")))?;
        let imported = bev_nn::onnx::import(&m).map_err(not)?;
        let meta: HashMap<String, String> = m.metadata_props.iter().map(|e| (e.key.clone(), e.value.clone())).collect();
        let contract = Contract::from_metadata(&meta)
            .map_err(|problems| NativeRefusal::Contract(DriverError::Contract { path: path.to_path_buf(), problems }))?;
        let net = imported.net;
        let mut errs = Vec::new();
        if imported.past_steps != contract.past_m + 1 || imported.future_steps != contract.future_m {
            errs.push(format!(
                "inputs take {} past and {} future rows; the metadata's window needs {} and {}",
                imported.past_steps,
                imported.future_steps,
                contract.past_m + 1,
                contract.future_m
            ));
        }
        if net.arch.n_road != contract.n_road() {
            errs.push(format!("inputs have {} road features; the metadata lists {}", net.arch.n_road, contract.n_road()));
        }
        if !errs.is_empty() {
            return Err(NativeRefusal::Contract(DriverError::Contract { path: path.to_path_buf(), problems: errs }));
        }
        Ok(DriverModel { path: path.to_path_buf(), contract, sha256: sha256.to_string(), engine: Engine::Native(Box::new(net)) })
    }

    fn load_ort(path: &Path, bytes: &[u8], sha256: String, intra_threads: usize) -> Result<DriverModel, DriverError> {
        let env = environment()?;
        let load = |message: String| DriverError::Load { path: path.to_path_buf(), message };
        let session = Session::builder(env)
            .and_then(|b| Ok(b.with_intra_threads(intra_threads.max(1))?))
            .and_then(|b| Ok(b.with_inter_threads(1)?))
            // ONNX Runtime's idle threads would otherwise spin after each call
            // and take the cores from the rayon workers that run next.
            .and_then(|b| Ok(b.with_intra_op_spinning(false)?))
            .and_then(|b| Ok(b.with_inter_op_spinning(false)?))
            .and_then(|mut b| b.commit_from_memory(bytes))
            .map_err(|e| load(format!("not a loadable ONNX model: {e}")))?;
        let meta: HashMap<String, String> = {
            let m = session.metadata().map_err(|e| load(format!("reading metadata: {e}")))?;
            let keys = m.custom_keys().map_err(|e| load(format!("reading metadata: {e}")))?;
            keys.into_iter().filter_map(|k| m.custom(&k).map(|v| (k, v))).collect()
        };
        let contract = Contract::from_metadata(&meta).map_err(|problems| DriverError::Contract { path: path.to_path_buf(), problems })?;
        let mut errs = Vec::new();
        let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
        if names.len() != 2 || !names.contains(&"past") || !names.contains(&"future") {
            errs.push(format!("inputs: expected exactly `past` and `future`, found {names:?}"));
        }
        let (sp, sf) = (contract.past_m as i64 + 1, contract.future_m as i64);
        for i in session.inputs() {
            match i.name() {
                "past" => check_shape("input `past`", i.dtype(), &[None, Some(sp), Some(contract.n_past() as i64)], &mut errs),
                "future" => check_shape("input `future`", i.dtype(), &[None, Some(sf), Some(contract.n_road() as i64)], &mut errs),
                _ => {}
            }
        }
        match session.outputs() {
            [o] => check_shape(&format!("output `{}`", o.name()), o.dtype(), &[None, Some(sf), Some(1)], &mut errs),
            outs => errs.push(format!("outputs: expected one, found {}", outs.len())),
        }
        if !errs.is_empty() {
            return Err(DriverError::Contract { path: path.to_path_buf(), problems: errs });
        }
        Ok(DriverModel { path: path.to_path_buf(), contract, sha256, engine: Engine::Ort(Mutex::new(session)) })
    }

    /// Run `n` windows (row-major `past` (n, s_P+1, n_past) and `future`
    /// (n, s_F, n_road), already scaled); returns the (n, s_F) raw outputs.
    pub fn predict(&self, past: &[f32], future: &[f32], n: usize) -> Result<Vec<f32>, DriverError> {
        let c = &self.contract;
        let (sp, sf) = ((c.past_m + 1) * c.n_past(), c.future_m * c.n_road());
        if past.len() != n * sp || future.len() != n * sf {
            return Err(DriverError::Inference {
                driver: c.driver_id.clone(),
                message: format!("{n} windows need {} past and {} future values, got {} and {}", n * sp, n * sf, past.len(), future.len()),
            });
        }
        let data = match &self.engine {
            Engine::Native(net) => net.predict(past, future, n, c.past_m + 1, c.future_m, NATIVE_CHUNK),
            Engine::Ort(session) => self.predict_ort(session, past, future, n)?,
        };
        if let Some(bad) = data.iter().position(|v| !v.is_finite()) {
            return Err(DriverError::NonFinite { driver: c.driver_id.clone(), window: bad / c.future_m, step: bad % c.future_m });
        }
        Ok(data)
    }

    fn predict_ort(&self, session: &Mutex<Session>, past: &[f32], future: &[f32], n: usize) -> Result<Vec<f32>, DriverError> {
        let c = &self.contract;
        let fail = |message: String| DriverError::Inference { driver: c.driver_id.clone(), message };
        let tp = TensorRef::from_array_view(([n, c.past_m + 1, c.n_past()], past)).map_err(|e| fail(e.to_string()))?;
        let tf = TensorRef::from_array_view(([n, c.future_m, c.n_road()], future)).map_err(|e| fail(e.to_string()))?;
        let mut session = session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session.run(ort::inputs!["past" => tp, "future" => tf]).map_err(|e| fail(e.to_string()))?;
        let (shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(|e| fail(e.to_string()))?;
        let want = [n as i64, c.future_m as i64, 1];
        if shape.iter().copied().ne(want) {
            return Err(fail(format!("output shape {:?}, expected {want:?}", shape.iter().collect::<Vec<_>>())));
        }
        Ok(data.to_vec())
    }
}

/// Why the native engine did not take a model: not of the family (ONNX
/// Runtime may still run it), or of the family but breaking the contract.
enum NativeRefusal {
    NotFamily(String),
    Contract(DriverError),
}

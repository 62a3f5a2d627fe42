//! Valhalla: the installed binaries, tile builds, a managed local server and
//! an HTTP client for the APIs the route processor uses.
//!
//! The binaries come from the `pyvalhalla` wheel (unpacked by `just setup`);
//! no Python is needed to run them.

pub mod api;
pub mod build;
pub mod client;
pub mod polyline;
pub mod server;
pub mod spec;
pub mod terrain;

use std::path::PathBuf;

pub use client::{Client, ClientOptions};
pub use server::ManagedServer;
pub use spec::{ValhallaSpec, ValhallaTarget};

/// The Valhalla release the project is tested against.
pub const VERSION: &str = "3.9.1";

#[derive(Debug, thiserror::Error)]
pub enum ValhallaError {
    #[error("Valhalla binaries not found at {0} (run `just setup`, or set BEV_BATCH_VALHALLA_BIN)")]
    NotInstalled(PathBuf),
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    #[error("valhalla_build_tiles failed ({status}); last output:\n{log}")]
    BuildFailed { status: String, log: String },
    #[error("DEM {path}: {message}")]
    BadDem { path: PathBuf, message: String },
    #[error("Valhalla server did not become ready within {secs} s on {url}; its log:\n{log}")]
    NotReady { url: String, secs: u64, log: String },
    #[error("Valhalla {endpoint}: HTTP {status}, error {code}: {message}")]
    Api { endpoint: String, status: u16, code: i64, message: String },
    #[error("Valhalla {endpoint}: {message}")]
    Transport { endpoint: String, message: String },
    #[error("Valhalla {endpoint}: unexpected response: {message}")]
    BadResponse { endpoint: String, message: String },
}

/// Directory holding `valhalla_service` and `valhalla_build_tiles`.
pub fn bin_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("BEV_BATCH_VALHALLA_BIN") {
        return PathBuf::from(p);
    }
    tools_home().join(format!("valhalla-{VERSION}/valhalla/bin"))
}

/// `$BEV_BATCH_HOME`, default `~/.cache/bev-batch`: where `just setup` puts tools.
pub fn tools_home() -> PathBuf {
    if let Some(p) = std::env::var_os("BEV_BATCH_HOME") {
        return PathBuf::from(p);
    }
    let home = std::env::var_os("HOME").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("."));
    home.join(".cache/bev-batch")
}

/// Path of one Valhalla executable, checked to exist.
pub fn binary(name: &str) -> Result<PathBuf, ValhallaError> {
    let p = bin_dir().join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(ValhallaError::NotInstalled(p))
    }
}

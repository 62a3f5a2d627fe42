//! Expensive things built once per run and shared by every rayon worker:
//! the Valhalla client (and the local server behind it, started lazily on the
//! first cache miss and stopped at the end) and the feature cache.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};

use crate::features::cache::FeatureCache;
use crate::valhalla::{Client, ManagedServer};
use crate::valhalla::{ValhallaSpec, ValhallaTarget};

pub struct Services {
    pub valhalla: Option<ValhallaService>,
    pub cache: FeatureCache,
    /// Ignore cache hits (entries are rewritten).
    pub refresh: bool,
}

pub struct ValhallaService {
    pub spec: ValhallaSpec,
    state: Mutex<Option<Result<(Arc<Client>, Option<ManagedServer>), ServiceError>>>,
    restarts: AtomicU32,
    /// Requests of clients replaced after a restart.
    retired_requests: std::sync::atomic::AtomicU64,
}

/// Restarts of a server this run started, at most, per run: a server that
/// keeps dying is a problem to report, not to hide.
pub const MAX_RESTARTS: u32 = 3;

impl Services {
    pub fn new(valhalla: Option<&ValhallaSpec>, cache_dir: PathBuf, refresh: bool) -> Services {
        Services {
            valhalla: valhalla.map(|s| ValhallaService {
                spec: s.clone(),
                state: Mutex::new(None),
                restarts: AtomicU32::new(0),
                retired_requests: std::sync::atomic::AtomicU64::new(0),
            }),
            cache: FeatureCache::new(&cache_dir),
            refresh,
        }
    }

    /// Requests sent to Valhalla so far.
    pub fn valhalla_requests(&self) -> u64 {
        self.valhalla.as_ref().map(|v| v.requests()).unwrap_or(0)
    }

    /// Restarts of the server this run started.
    pub fn valhalla_restarts(&self) -> u32 {
        self.valhalla.as_ref().map(|v| v.restarts()).unwrap_or(0)
    }

    /// Stop a server this run started.
    pub fn shutdown(&self) {
        if let Some(v) = &self.valhalla {
            v.shutdown();
        }
    }
}

/// The Valhalla this run talks to could not be reached or started (kept,
/// and cloned to every item that asks, so it is reported without retrying).
#[derive(Clone, Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("no tiles in {0} (build them with `bev-batch valhalla build` or `just tiles`)")]
    NoTiles(PathBuf),
    /// Starting the local server failed.
    #[error("{0}")]
    Start(String),
    /// The HTTP client could not be made for the URL.
    #[error("{0}")]
    Client(String),
}

impl ValhallaService {
    pub fn dataset(&self) -> &str {
        &self.spec.dataset
    }

    /// The shared client; starts the local server on first use. A failed
    /// start is remembered, so every item reports it without retrying.
    pub fn client(&self) -> Result<Arc<Client>, ServiceError> {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        match st.get_or_insert_with(|| self.connect()) {
            Ok((c, _)) => Ok(c.clone()),
            Err(e) => Err(e.clone()),
        }
    }

    fn connect(&self) -> Result<(Arc<Client>, Option<ManagedServer>), ServiceError> {
        let client = |u: &str| Client::new(u, self.spec.client.clone()).map_err(|e| ServiceError::Client(e.to_string()));
        match &self.spec.target {
            ValhallaTarget::Url(u) => Ok((Arc::new(client(u)?), None)),
            ValhallaTarget::Tiles { dir, dem } => {
                if !dir.join("tiles").is_dir() {
                    return Err(ServiceError::NoTiles(dir.clone()));
                }
                let srv =
                    ManagedServer::start_with(&dir.join("tiles"), dem.as_deref(), self.spec.server_threads, self.spec.max_trace_points)
                        .map_err(|e| ServiceError::Start(e.to_string()))?;
                Ok((Arc::new(client(&srv.url)?), Some(srv)))
            }
        }
    }

    /// `call` with the shared client; after a transport failure (`call`
    /// says which failures are: `(error, true)`) on a server this run
    /// started and that has died, the server is restarted ([`Self::recover`])
    /// and `call` made again. The one retry loop of every Valhalla request.
    pub fn with_client<T, E: std::fmt::Display>(
        &self,
        mut call: impl FnMut(&Client) -> Result<T, (E, bool)>,
        service: impl Fn(ServiceError) -> E,
    ) -> Result<T, E> {
        let mut client = self.client().map_err(&service)?;
        loop {
            match call(&client) {
                Ok(t) => return Ok(t),
                Err((e, true)) if self.recover(&client) => {
                    tracing::warn!("retrying after the Valhalla failure: {e}");
                    client = self.client().map_err(&service)?;
                }
                Err((e, _)) => return Err(e),
            }
        }
    }

    pub fn requests(&self) -> u64 {
        let st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let retired = self.retired_requests.load(Ordering::Relaxed);
        match st.as_ref() {
            Some(Ok((c, _))) => retired + c.requests(),
            _ => retired,
        }
    }

    /// Times the server this run started was restarted after dying.
    pub fn restarts(&self) -> u32 {
        self.restarts.load(Ordering::Relaxed)
    }

    /// After a transport failure with `failed`: is a retry worth it? Yes if
    /// another worker already replaced the client, or if the server this
    /// run started has died and could be started again (at most
    /// [`MAX_RESTARTS`] times). A server we do not manage (`url:`) is never
    /// restarted.
    pub fn recover(&self, failed: &Arc<Client>) -> bool {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let Some(Ok((current, srv))) = st.as_mut() else { return false };
        if !Arc::ptr_eq(current, failed) {
            return true;
        }
        let Some(srv) = srv.as_mut() else { return false };
        if srv.is_alive() || self.restarts.load(Ordering::Relaxed) >= MAX_RESTARTS {
            return false;
        }
        tracing::warn!("the Valhalla server this run started (pid {}) has died; starting it again", srv.pid());
        self.restarts.fetch_add(1, Ordering::Relaxed);
        self.retired_requests.fetch_add(current.requests(), Ordering::Relaxed);
        let next = self.connect();
        let ok = next.is_ok();
        *st = Some(next);
        ok
    }

    pub fn shutdown(&self) {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(Ok((_, Some(srv)))) = st.as_mut() {
            srv.stop();
        }
    }
}

//! A Valhalla server the engine starts itself: on a free 127.0.0.1 port, with
//! a config written from the template, stopped (SIGKILL of its own pid) when
//! dropped. `valhalla_service` ignores SIGTERM for its drain period, and we
//! never want to signal anything we did not start.
//!
//! A server must never outlive the process that started it, however that
//! process ends. Three layers see to it:
//! - `Drop` stops it on every normal path (errors included);
//! - [`stop_all`] stops every live one; `main` calls it when SIGINT, SIGTERM
//!   or SIGHUP arrives, before exiting with 128 + the signal's number;
//! - on Linux the kernel kills it (`PR_SET_PDEATHSIG`, SIGKILL) when our
//!   process dies for any other reason: SIGKILL, a crash, or a `static`
//!   server (as a test harness keeps) that is never dropped.
//!
//! The death signal fires when the *thread* that forked the child ends, not
//! the process, so servers are forked by one spawner thread that lives as
//! long as the process (a rayon worker or a test's thread would kill the
//! server with it).

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use serde_json::Value;

use super::{binary, ValhallaError};

const TEMPLATE: &str = include_str!("config_template.json");

/// Valhalla's JSON config for a tile dir, an optional DEM dir and a listen address.
pub fn config(tile_dir: &Path, elevation: Option<&Path>, listen: &str, ipc_prefix: &str) -> Value {
    let mut c: Value = serde_json::from_str(TEMPLATE).expect("template is valid JSON");
    c["mjolnir"]["tile_dir"] = Value::String(tile_dir.display().to_string());
    match elevation {
        Some(e) => c["additional_data"]["elevation"] = Value::String(e.display().to_string()),
        None => {
            if let Some(m) = c.as_object_mut() {
                m.remove("additional_data");
            }
        }
    }
    let svc = &mut c["httpd"]["service"];
    svc["listen"] = Value::String(listen.to_string());
    svc["loopback"] = Value::String(format!("ipc://{ipc_prefix}-loopback"));
    svc["interrupt"] = Value::String(format!("ipc://{ipc_prefix}-interrupt"));
    c
}

/// A free TCP port on 127.0.0.1 (bound then released).
pub fn free_port() -> Result<u16, ValhallaError> {
    let l = TcpListener::bind("127.0.0.1:0").map_err(|source| ValhallaError::Io { what: "binding 127.0.0.1:0".into(), source })?;
    l.local_addr().map(|a| a.port()).map_err(|source| ValhallaError::Io { what: "local_addr".into(), source })
}

/// Every server of this process still running: (pid, work dir).
static LIVE: Mutex<Vec<(u32, PathBuf)>> = Mutex::new(Vec::new());
/// Held from a server's spawn until it is in [`LIVE`] (see `start_with`).
static STARTING: Mutex<()> = Mutex::new(());

type SpawnRequest = (Command, mpsc::Sender<std::io::Result<Child>>);

/// Start `cmd` from the process-lifetime spawner thread, tied to this
/// process: on Linux the child gets SIGKILL when we die.
fn spawn_tied(cmd: Command) -> std::io::Result<Child> {
    static SPAWNER: OnceLock<Mutex<mpsc::Sender<SpawnRequest>>> = OnceLock::new();
    let tx = SPAWNER.get_or_init(|| {
        let (tx, rx) = mpsc::channel::<SpawnRequest>();
        std::thread::Builder::new()
            .name("valhalla-spawner".into())
            .spawn(move || {
                // Never returns while the process lives: the channel's
                // sender is in a static, so `recv` only blocks.
                for (mut cmd, reply) in rx {
                    tie_to_parent(&mut cmd);
                    let _ = reply.send(cmd.spawn());
                }
                // The sender is gone only as the process exits; keep this
                // thread (the children's "parent") alive until then.
                loop {
                    std::thread::park();
                }
            })
            .expect("spawning the valhalla-spawner thread");
        Mutex::new(tx)
    });
    let (reply_tx, reply_rx) = mpsc::channel();
    let sent = tx.lock().unwrap_or_else(|e| e.into_inner()).send((cmd, reply_tx));
    match (sent, reply_rx.recv()) {
        (Ok(()), Ok(r)) => r,
        _ => Err(std::io::Error::other("the valhalla-spawner thread is gone")),
    }
}

#[cfg(target_os = "linux")]
fn tie_to_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: the closure runs in the forked child before exec and only
    // calls async-signal-safe functions (prctl, getppid, _exit).
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent may have died between fork and prctl.
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn tie_to_parent(_cmd: &mut Command) {}

/// SIGKILL every server this process started and still runs, and remove
/// their work dirs: for a signal handler that is about to exit the process
/// (nothing else is stopped or flushed). Returns how many were stopped.
pub fn stop_all() -> usize {
    let _starting = STARTING.lock().unwrap_or_else(|e| e.into_inner());
    let live = std::mem::take(&mut *LIVE.lock().unwrap_or_else(|e| e.into_inner()));
    for (pid, work) in &live {
        #[cfg(unix)]
        // SAFETY: plain syscalls on a pid we started and have not reaped
        // (a reaped pid is removed from LIVE first, in `stop`).
        unsafe {
            libc::kill(*pid as libc::pid_t, libc::SIGKILL);
            libc::waitpid(*pid as libc::pid_t, std::ptr::null_mut(), 0);
        }
        let _ = std::fs::remove_dir_all(work);
    }
    live.len()
}

pub struct ManagedServer {
    child: Child,
    pub url: String,
    pub port: u16,
    work: PathBuf,
}

impl ManagedServer {
    /// Start `valhalla_service` on the tiles in `tile_dir` and wait until `/status` answers.
    pub fn start(tile_dir: &Path, elevation: Option<&Path>, threads: usize) -> Result<ManagedServer, ValhallaError> {
        Self::start_with(tile_dir, elevation, threads, crate::valhalla::spec::MAX_TRACE_POINTS)
    }

    /// [`ManagedServer::start`] accepting `max_trace_points` points per
    /// `/trace_attributes` request (`service_limits.trace.max_shape`).
    pub fn start_with(
        tile_dir: &Path,
        elevation: Option<&Path>,
        threads: usize,
        max_trace_points: usize,
    ) -> Result<ManagedServer, ValhallaError> {
        let bin = binary("valhalla_service")?;
        let port = free_port()?;
        let work = std::env::temp_dir().join(format!("bev-batch-valhalla-{}-{port}", std::process::id()));
        std::fs::create_dir_all(&work).map_err(|source| ValhallaError::Io { what: work.display().to_string(), source })?;
        let cfg_path = work.join("valhalla.json");
        let mut cfg = config(tile_dir, elevation, &format!("tcp://127.0.0.1:{port}"), &work.join("ipc").display().to_string());
        cfg["service_limits"]["trace"]["max_shape"] = Value::from(max_trace_points);
        std::fs::write(&cfg_path, serde_json::to_vec_pretty(&cfg).unwrap_or_default())
            .map_err(|source| ValhallaError::Io { what: cfg_path.display().to_string(), source })?;
        let log_path = work.join("service.log");
        let log = std::fs::File::create(&log_path).map_err(|source| ValhallaError::Io { what: log_path.display().to_string(), source })?;
        let log2 = log.try_clone().map_err(|source| ValhallaError::Io { what: "log".into(), source })?;
        let mut cmd = Command::new(&bin);
        cmd.arg(&cfg_path).arg(threads.max(1).to_string()).stdin(Stdio::null()).stdout(log).stderr(log2);
        // The server is visible (its command line names `work`) from its
        // exec on, a moment before `spawn` returns; a signal handler's
        // `stop_all` waits for this block, so it never misses a server
        // that is starting.
        let child = {
            let _starting = STARTING.lock().unwrap_or_else(|e| e.into_inner());
            let child = spawn_tied(cmd).map_err(|source| ValhallaError::Io { what: format!("starting {}", bin.display()), source })?;
            LIVE.lock().unwrap_or_else(|e| e.into_inner()).push((child.id(), work.clone()));
            child
        };
        let mut server = ManagedServer { child, url: format!("http://127.0.0.1:{port}"), port, work };
        server.wait_ready(Duration::from_secs(30))?;
        tracing::info!(url = %server.url, pid = server.child.id(), "valhalla started");
        Ok(server)
    }

    fn wait_ready(&mut self, limit: Duration) -> Result<(), ValhallaError> {
        let http = reqwest::blocking::Client::builder()
            .timeout(Duration::from_millis(500))
            .build()
            .map_err(|e| ValhallaError::Transport { endpoint: "status".into(), message: e.to_string() })?;
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Err(ValhallaError::NotReady {
                    url: self.url.clone(),
                    secs: t0.elapsed().as_secs(),
                    log: format!("exited with {status}\n{}", self.log_tail()),
                });
            }
            if let Ok(r) = http.get(format!("{}/status", self.url)).send() {
                if r.status().is_success() {
                    return Ok(());
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Err(ValhallaError::NotReady { url: self.url.clone(), secs: limit.as_secs(), log: self.log_tail() })
    }

    /// Is the process still running?
    pub fn is_alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The last lines of the server's log.
    pub fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(self.work.join("service.log")).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(20)..].join("\n")
    }

    /// Stop the server (SIGKILL of exactly the process we started).
    pub fn stop(&mut self) {
        let pid = self.child.id();
        LIVE.lock().unwrap_or_else(|e| e.into_inner()).retain(|(p, _)| *p != pid);
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.work);
    }
}

impl Drop for ManagedServer {
    fn drop(&mut self) {
        self.stop();
    }
}

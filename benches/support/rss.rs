//! Run the release `bev-batch` as a user does and read its peak RSS
//! (wait4's ru_maxrss) and wall time. Shared by the benches that measure it.

use std::process::Command;
use std::time::Instant;

/// `bev-batch ARGS…`, stdout and stderr discarded: (exit code, wall s, peak RSS MB).
pub fn measure(args: &[&str]) -> (i32, f64, f64) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_bev-batch"))
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let mut status = 0;
    // SAFETY: plain wait4 on our own child; rusage is written by the kernel.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = child.id() as libc::pid_t;
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
    assert_eq!(r, pid, "wait4");
    let wall_s = t0.elapsed().as_secs_f64();
    let _ = child.try_wait();
    (libc::WEXITSTATUS(status), wall_s, ru.ru_maxrss as f64 / 1024.0)
}

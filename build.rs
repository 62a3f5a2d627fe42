//! The build's identity for the run journal: a digest of the sources that
//! decide an item's results (this crate's `src/`, the workspace crates, the
//! locked dependency versions). The journal keys items by it, so a rerun
//! after the engine changed (a `git pull`, a local edit) computes its items
//! again instead of reusing what an earlier build computed; the crate
//! version alone does not change between commits.

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

const ROOTS: [&str; 3] = ["src", "crates", "Cargo.lock"];

fn collect(p: &Path, out: &mut Vec<PathBuf>) {
    if p.is_dir() {
        let Ok(rd) = std::fs::read_dir(p) else { return };
        for e in rd.flatten() {
            let path = e.path();
            // A nested build directory is output, not source.
            if path.file_name().is_some_and(|n| n == "target") {
                continue;
            }
            collect(&path, out);
        }
    } else if p.is_file() {
        out.push(p.to_path_buf());
    }
}

fn main() {
    let mut files = Vec::new();
    for r in ROOTS {
        collect(Path::new(r), &mut files);
        println!("cargo:rerun-if-changed={r}");
    }
    files.sort();
    let mut h = Sha256::new();
    for f in &files {
        h.update(f.to_string_lossy().as_bytes());
        h.update([0]);
        h.update(std::fs::read(f).unwrap_or_default());
        h.update([0]);
    }
    let hex: String = h.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect();
    println!("cargo:rustc-env=BEV_BATCH_SOURCE_DIGEST={hex}");
}

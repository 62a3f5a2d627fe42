//! Pipeline YAML: any text either compiles or yields located errors; never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    // A directory that does not exist: relative paths in the text resolve
    // there, so the target never reads (or globs over) the machine's files.
    let file = Path::new("/nonexistent-bev-batch-fuzz/pipeline.yaml");
    if let Err(errors) = bev_batch::config::compile_str(file, text) {
        // Every error must render (Display walks the positions).
        let _ = errors.to_string();
    }
});

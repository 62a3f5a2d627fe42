//! Every file in tests/bad_inputs/pipelines/ must fail validation with the errors its
//! `# expect: LINE:COL: MESSAGE` header lines name (a prefix of the message),
//! and never panic.

use std::path::{Path, PathBuf};

use bev_batch::config::load_pipeline;

fn cases() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/bad_inputs/pipelines");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_str().unwrap().chars().next().unwrap().is_ascii_digit())
        .collect();
    files.sort();
    files
}

#[test]
fn at_least_fifteen_malformed_pipelines() {
    assert!(cases().len() >= 15, "{} cases", cases().len());
}

#[test]
fn each_malformed_pipeline_gives_its_expected_errors() {
    let mut failures = Vec::new();
    for case in cases() {
        let text = std::fs::read_to_string(&case).unwrap();
        let expects: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("# expect: ")).collect();
        assert!(!expects.is_empty(), "{} has no `# expect:` line", case.display());
        let errs = match load_pipeline(&case) {
            Ok(_) => {
                failures.push(format!("{}: validated but should not", case.display()));
                continue;
            }
            Err(e) => e,
        };
        let rendered: Vec<String> = errs.0.iter().map(|e| e.to_string()).collect();
        if ["25_", "31_"].iter().any(|p| case.file_name().unwrap().to_str().unwrap().starts_with(p)) {
            assert_eq!(rendered.len(), 1, "one problem, one error: {rendered:?}");
        }
        for exp in &expects {
            // `LINE:COL: message` is relative to the case file unless it names another file.
            let ok = rendered.iter().any(|r| {
                let file_name = case.file_name().unwrap().to_str().unwrap();
                r.contains(&format!("{file_name}:{exp}")) || (exp.contains(".yaml:") && r.contains(exp))
            });
            if !ok {
                failures.push(format!("{}:\n  expected: {exp}\n  got:\n    {}", case.display(), rendered.join("\n    ")));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn shipped_pipelines_validate() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "yaml") {
            load_pipeline(&p).unwrap_or_else(|e| panic!("{}:\n{e}", p.display()));
        }
    }
}

/// `stops: auto` draws the driver's stops, with an uncertainty stage too:
/// `predicted` is one drive, with its stops, and the uncertainty stage draws
/// its drives on the profile before them (`v_pass_mps`).
#[test]
fn stops_auto_draws_the_stops_with_an_uncertainty_stage_too() {
    use bev_batch::stages::driver::StopsMode;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
    let stops = |f: &str| load_pipeline(&dir.join(f)).unwrap().driver_stage().map(|(_, dp)| dp.stops);
    assert_eq!(stops("urban_vs_hilly.yaml"), Some(StopsMode::Auto), "its uncertainty stage judges `predicted`");
    assert_eq!(stops("drivers_helsinki.yaml"), Some(StopsMode::Auto));
    assert!(StopsMode::Auto.draws(true) && !StopsMode::Auto.draws(false));
    assert!(StopsMode::Drawn.draws(true) && !StopsMode::Model.draws(true));
}

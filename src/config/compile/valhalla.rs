//! The `valhalla:` section: a local tile directory (a managed server) or a URL, and the client's limits.

use super::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawValhalla {
    tiles: Option<PathBuf>,
    url: Option<String>,
    dataset: Option<String>,
    #[serde(default = "d_timeout")]
    timeout_s: f64,
    #[serde(default = "d_retries")]
    retries: u32,
    #[serde(default = "d_conc")]
    concurrency: usize,
    #[serde(default = "d_threads")]
    server_threads: usize,
    #[serde(default = "d_trace_points")]
    max_trace_points: usize,
}
fn d_trace_points() -> usize {
    crate::valhalla::spec::MAX_TRACE_POINTS
}
fn d_timeout() -> f64 {
    30.0
}
fn d_retries() -> u32 {
    3
}
fn d_conc() -> usize {
    4
}
fn d_threads() -> usize {
    2
}

pub(super) fn compile_valhalla(cx: &mut Ctx<'_>) -> Option<ValhallaSpec> {
    let at = NodePath::root().key("valhalla");
    let v = cx.doc.get(&at)?.clone();
    let raw = cx.ok(cx.doc.deserialize::<RawValhalla>(&v, &at))?;
    let client = crate::valhalla::ClientOptions {
        timeout_s: raw.timeout_s,
        retries: raw.retries,
        concurrency: raw.concurrency.max(1),
        ..Default::default()
    };
    if !(raw.timeout_s.is_finite() && raw.timeout_s > 0.0 && raw.timeout_s <= 3600.0) {
        cx.err(&at.key("timeout_s"), format!("expected 0 < seconds ≤ 3600, found {}", raw.timeout_s));
    }
    if !(1..=64).contains(&raw.concurrency) {
        cx.err(&at.key("concurrency"), format!("expected 1 to 64 requests in flight, found {}", raw.concurrency));
    }
    if !(1..=64).contains(&raw.server_threads) {
        cx.err(&at.key("server_threads"), format!("expected 1 to 64 server threads, found {}", raw.server_threads));
    }
    if !(100..=1_000_000).contains(&raw.max_trace_points) {
        cx.err(&at.key("max_trace_points"), format!("expected 100 to 1000000 points per request, found {}", raw.max_trace_points));
    }
    if raw.retries > 10 {
        cx.err(&at.key("retries"), format!("expected at most 10 retries, found {}", raw.retries));
    }
    let (target, dataset) = match (raw.tiles, raw.url) {
        (Some(t), None) => {
            let dir = cx.resolve(&t);
            match crate::valhalla::build::read_dataset(&dir) {
                Ok(ds) => {
                    if let Some(want) = &raw.dataset {
                        if *want != ds.dataset_id {
                            cx.err(
                                &at.key("dataset"),
                                format!(
                                    "the tiles in {} are dataset {} but the pipeline expects {want}; rebuild them or update `dataset:`",
                                    dir.display(),
                                    ds.dataset_id
                                ),
                            );
                        }
                    }
                    (ValhallaTarget::Tiles { dir, dem: ds.dem.clone() }, ds.dataset_id)
                }
                Err(_) => match raw.dataset {
                    // No tiles yet: fine as long as every route is cached.
                    Some(d) => (ValhallaTarget::Tiles { dir, dem: None }, d),
                    None => {
                        cx.err(
                            &at.key("tiles"),
                            format!(
                                "no {} in {}: build the tiles with `bev-batch valhalla build`, or name the dataset with `dataset:`",
                                crate::valhalla::build::DATASET_FILE,
                                dir.display()
                            ),
                        );
                        return None;
                    }
                },
            }
        }
        (None, Some(u)) => {
            if !u.starts_with("http://") {
                cx.err(&at.key("url"), format!("expected an http:// URL (TLS is not built in), found `{u}`"));
                return None;
            }
            match raw.dataset {
                Some(d) => (ValhallaTarget::Url(u), d),
                None => {
                    cx.err(&at, "with `url:` name the map data with `dataset:` (it is part of every cache key)");
                    return None;
                }
            }
        }
        _ => {
            cx.err(&at, "give exactly one of `tiles:` (a dir made by `bev-batch valhalla build`) or `url:`");
            return None;
        }
    };
    Some(ValhallaSpec { target, dataset, client, server_threads: raw.server_threads.max(1), max_trace_points: raw.max_trace_points })
}

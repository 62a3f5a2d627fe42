//! Valhalla responses: the first byte picks the endpoint, the rest is the
//! body. Parsed bodies go through what the route processor does with them
//! (shape decoding, consistency checks, the 1 m grid), so a response that
//! would crash the engine is found here.
#![no_main]

use bev_batch::features::grid;
use bev_batch::valhalla::api::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else { return };
    let Ok(text) = std::str::from_utf8(body) else { return };
    match which % 5 {
        0 => trace(text),
        1 => {
            if let Ok(r) = serde_json::from_str::<RouteResponse>(text) {
                let _ = bev_batch::valhalla::client::route_points(&r);
            }
        }
        2 => {
            let _ = serde_json::from_str::<Vec<LocateResult>>(text);
        }
        3 => {
            let _ = serde_json::from_str::<HeightResponse>(text);
        }
        _ => {
            let _ = serde_json::from_str::<StatusResponse>(text);
            let _ = serde_json::from_str::<ErrorBody>(text);
        }
    }
});

/// A trace response (optionally followed by a locate response after a NUL
/// byte) through matching, sign assignment and the grid.
fn trace(text: &str) {
    let (t, l) = text.split_once('\0').unwrap_or((text, "[]"));
    let Ok(t) = serde_json::from_str::<TraceResponse>(t) else { return };
    let Ok(m) = grid::matched(&t) else { return };
    // The engine only meets shapes as long as the routes it sends (checked
    // against the trace limits); bound the grid so one input is not minutes.
    if m.cum.last().copied().unwrap_or(0.0) > 20_000.0 {
        return;
    }
    let located: Vec<LocateResult> = serde_json::from_str(l).unwrap_or_default();
    let headings = grid::edge_headings(&t, &m);
    let _ = grid::edge_midpoints(&t, &m);
    let empty = LocateResult { edges: Vec::new() };
    let signs: Vec<grid::EdgeSigns> = t
        .edges
        .iter()
        .zip(&headings)
        .enumerate()
        .map(|(i, (e, h))| grid::signs_for(e, *h, located.get(i).unwrap_or(&empty)))
        .collect();
    let pts = grid::height_points(&m, 10);
    let heights: Vec<Option<f64>> = pts.iter().enumerate().map(|(i, _)| Some((i % 7) as f64)).collect();
    let p = grid::GridParams { height_stride_m: 10, grade_window_m: 15 };
    let _ = grid::build(&t, &m, &signs, &heights, &p);
}

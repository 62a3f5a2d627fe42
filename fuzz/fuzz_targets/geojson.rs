//! GeoJSON routes: parse, then the same route checks the engine applies.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(routes) = bev_batch::sources::geojson::parse(Path::new("fuzz.geojson"), text) {
        for r in routes {
            if bev_batch::stages::features::check_route(&r.points).is_ok() {
                let _ = bev_batch::features::geometry::cumulative_m(&r.points);
            }
        }
    }
});

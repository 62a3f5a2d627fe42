//! Work items and the human-readable plan (`bev-batch plan`).

use std::fmt::Write;

use crate::config::Pipeline;
use crate::sources::RouteKind;

/// One route × driver × vehicle, by index into the pipeline's lists.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorkItem {
    pub route: usize,
    pub driver: usize,
    pub vehicle: usize,
}

/// All items in a fixed order (route, then driver, then vehicle), restricted
/// to the route ids in `only` when it is not empty.
/// A plan that cannot be made from the pipeline and the command line.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("--only: unknown route id `{id}`; route ids are: {known}")]
    UnknownRoute { id: String, known: String },
}

pub fn work_items(p: &Pipeline, only: &[String]) -> Result<Vec<WorkItem>, PlanError> {
    let plan = Plan::new(p, only, None)?;
    Ok((0..plan.len()).map(|ix| plan.item(ix)).collect())
}

/// The plan without a list of its items: the pipeline's routes in plan
/// order (restricted by `--only` and the shard), each with every driver ×
/// vehicle. An item is found from its plan index by arithmetic, so a run of a
/// million items holds 8 bytes per route, not a record per item.
pub struct Plan {
    routes: Vec<usize>,
    drivers: usize,
    vehicles: usize,
}

impl Plan {
    pub fn new(p: &Pipeline, only: &[String], shard: Option<(usize, usize)>) -> Result<Plan, PlanError> {
        for id in only {
            if !p.routes.iter().any(|r| &r.id == id) {
                let known: Vec<&str> = p.routes.iter().map(|r| r.id.as_str()).collect();
                return Err(PlanError::UnknownRoute { id: id.clone(), known: known.join(", ") });
            }
        }
        let selected = (0..p.routes.len()).filter(|&ri| only.is_empty() || only.contains(&p.routes[ri].id));
        // Shard I of N: every N-th route from the I-th (as [`shard`]).
        let routes = match shard {
            Some((i, n)) => selected.enumerate().filter(|(pos, _)| pos % n.max(1) == i).map(|(_, r)| r).collect(),
            None => selected.collect(),
        };
        Ok(Plan { routes, drivers: p.drivers.len(), vehicles: p.vehicles.len() })
    }

    /// Items per route (drivers × vehicles).
    pub fn per_route(&self) -> usize {
        self.drivers * self.vehicles
    }

    pub fn len(&self) -> usize {
        self.routes.len() * self.per_route()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn routes(&self) -> usize {
        self.routes.len()
    }

    /// The plan's routes (indices into the pipeline's), in plan order.
    pub fn route_indices(&self) -> &[usize] {
        &self.routes
    }

    /// The item at plan index `ix` (route, then driver, then vehicle).
    pub fn item(&self, ix: usize) -> WorkItem {
        let k = ix % self.per_route().max(1);
        WorkItem { route: self.routes[ix / self.per_route().max(1)], driver: k / self.vehicles.max(1), vehicle: k % self.vehicles.max(1) }
    }

    /// The plan indices of the items of the `pos`-th route of the plan.
    pub fn route_items(&self, pos: usize) -> std::ops::Range<usize> {
        pos * self.per_route()..(pos + 1) * self.per_route()
    }
}

/// Shard `index` of `count`: the items of every `count`-th route (by
/// position in the plan, from `index`), so shards are disjoint, cover the
/// plan, and stay balanced whatever the route ids are. A route's items
/// never split across shards (its route-phase stages run once).
pub fn shard(items: Vec<WorkItem>, index: usize, count: usize) -> Vec<WorkItem> {
    let mut pos = 0usize;
    let mut last = None;
    items
        .into_iter()
        .filter(|it| {
            if last.is_some_and(|r| r != it.route) {
                pos += 1;
            }
            last = Some(it.route);
            pos % count.max(1) == index
        })
        .collect()
}

/// Parse `I/N` (0 ≤ I < N).
pub fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("expected I/N with 0 ≤ I < N (e.g. 0/4), found `{s}`");
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n || n > 100_000 {
        return Err(bad());
    }
    Ok((i, n))
}

/// The DAG, the item count and the cache state, as text.
pub fn describe(p: &Pipeline, only: &[String]) -> Result<String, PlanError> {
    let items = work_items(p, only)?;
    let mut s = String::new();
    let _ = writeln!(s, "pipeline {} ({})", p.name, p.file.display());
    let _ = writeln!(s, "output   {}", p.output.dir.display());
    let _ = writeln!(s, "\nstages (execution order):");
    for st in &p.stages {
        let after = if st.after.is_empty() { String::new() } else { format!("  after: {}", st.after.join(", ")) };
        let _ = writeln!(s, "  {} [{}]{after}", st.id, st.config.type_name());
        let reads: Vec<String> = st.config.reads().iter().map(|c| c.key()).collect();
        let writes: Vec<String> = st.config.writes().iter().map(|c| c.key()).collect();
        let _ = writeln!(s, "      reads:  {}", reads.join(", "));
        let _ = writeln!(s, "      writes: {}", writes.join(", "));
    }
    let routes = items.iter().map(|i| i.route).collect::<std::collections::BTreeSet<_>>().len();
    let _ = writeln!(s, "\nwork items: {} = {} routes × {} drivers × {} vehicles", items.len(), routes, p.drivers.len(), p.vehicles.len());
    let _ = writeln!(s, "routes:");
    for r in &p.routes {
        if !only.is_empty() && !only.contains(&r.id) {
            continue;
        }
        let what = match &r.kind {
            RouteKind::DriveCycle { path } => format!("drive cycle {}", path.display()),
            RouteKind::GeoJson { path, index: None } => format!("GeoJSON {}", path.display()),
            RouteKind::GeoJson { path, index: Some(i) } => format!("GeoJSON {} feature {i}", path.display()),
            RouteKind::Od { from, to } => format!("O-D ({:.5}, {:.5}) → ({:.5}, {:.5})", from.0, from.1, to.0, to.1),
        };
        let state = cache_state(p, r);
        let _ = writeln!(s, "  {:<16} {what}{}", r.id, state.map(|x| format!("  [{x}]")).unwrap_or_default());
    }
    let drivers: Vec<&str> = p.drivers.iter().map(|d| d.id.as_str()).collect();
    let vehicles: Vec<String> = p.vehicles.iter().map(|v| format!("{} ({})", v.id, v.origin)).collect();
    let _ = writeln!(s, "drivers:  {}", drivers.join(", "));
    let _ = writeln!(s, "vehicles: {}", vehicles.join(", "));
    let map_routes: Vec<&crate::sources::RouteSpec> =
        p.routes.iter().filter(|r| r.kind.is_map_route() && (only.is_empty() || only.contains(&r.id))).collect();
    if map_routes.is_empty() || p.features_stage().is_none() {
        let _ = writeln!(s, "\ncache: no cached stages in this pipeline");
    } else {
        let hits = map_routes.iter().filter(|r| cache_state(p, r) == Some("features cached")).count();
        let _ = writeln!(
            s,
            "\ncache {}: {hits} of {} routes have cached features, {} will be computed by Valhalla ({})",
            p.cache_dir.display(),
            map_routes.len(),
            map_routes.len() - hits,
            p.valhalla.as_ref().map(|v| format!("dataset {}", v.dataset)).unwrap_or_default()
        );
    }
    Ok(s)
}

/// Whether a map route's features (or at least its routed geometry) are cached,
/// found without sending any request.
fn cache_state(p: &Pipeline, r: &crate::sources::RouteSpec) -> Option<&'static str> {
    let v = p.valhalla.as_ref()?;
    let fp = p.features_stage()?;
    let cache = crate::features::cache::FeatureCache::new(&p.cache_dir);
    let pts = match &r.kind {
        RouteKind::DriveCycle { .. } => return None,
        RouteKind::GeoJson { .. } => {
            let svc = crate::services::Services::new(None, p.cache_dir.clone(), false);
            match crate::sources::geometry(r, &svc) {
                Ok(Some(pts)) => pts,
                _ => return Some("unreadable"),
            }
        }
        RouteKind::Od { from, to } => {
            let key = crate::sources::od_key(&v.dataset, *from, *to);
            match crate::sources::cached_od_geometry(&cache, &key) {
                Some(pts) => pts,
                None => return Some("not routed yet"),
            }
        }
    };
    let key = crate::stages::features::cache_key(fp, &v.dataset, &pts);
    Some(if cache.contains(&key) { "features cached" } else { "features missing" })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_are_disjoint_cover_the_plan_and_keep_routes_whole() {
        let items: Vec<WorkItem> =
            (0..7).flat_map(|r| (0..2).flat_map(move |d| (0..3).map(move |v| WorkItem { route: r * 2, driver: d, vehicle: v }))).collect();
        let mut seen = Vec::new();
        for i in 0..3 {
            let s = shard(items.clone(), i, 3);
            let routes: std::collections::BTreeSet<usize> = s.iter().map(|x| x.route).collect();
            assert_eq!(s.len(), routes.len() * 6, "routes stay whole");
            seen.extend(s);
        }
        seen.sort_by_key(|x| (x.route, x.driver, x.vehicle));
        assert_eq!(seen, items);
        assert_eq!(shard(items.clone(), 0, 1), items);
        assert_eq!(parse_shard("2/4"), Ok((2, 4)));
        // The plan a run uses (no item list) is the same, shard by shard.
        let t = tempfile::tempdir().unwrap();
        let cycles = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/cycles");
        for (i, name) in ["udds", "hwfet", "us06", "a", "b"].iter().enumerate() {
            std::fs::copy(cycles.join(["udds.csv", "hwfet.csv", "us06.csv"][i % 3]), t.path().join(format!("{name}.csv"))).unwrap();
        }
        let yaml = "sources:\n  - {id: c, type: drive_cycle, path: \"*.csv\"}\ndrivers:\n  - {id: x}\n  - {id: y}\nvehicles:\n  - {id: leaf, preset: nissan_leaf_2016}\n  - {id: bolt, preset: chevrolet_bolt_2017}\n  - {id: m3, preset: tesla_model3_sr_2019}\nstages:\n  - {id: k, type: kinematics, profile: cycle}\n";
        std::fs::write(t.path().join("p.yaml"), yaml).unwrap();
        let p = crate::config::load_pipeline(&t.path().join("p.yaml")).unwrap();
        let all = work_items(&p, &[]).unwrap();
        assert_eq!(all.len(), 5 * 2 * 3);
        for (i, n) in [(0, 1), (0, 2), (1, 2), (2, 3)] {
            let plan = Plan::new(&p, &[], Some((i, n))).unwrap();
            let items: Vec<WorkItem> = (0..plan.len()).map(|ix| plan.item(ix)).collect();
            assert_eq!(items, shard(all.clone(), i, n), "shard {i}/{n}");
        }
        let only = Plan::new(&p, &["us06".to_string()], None).unwrap();
        assert_eq!((only.len(), only.routes()), (6, 1));
        for bad in ["4/4", "1", "a/2", "0/0", "-1/3"] {
            assert!(parse_shard(bad).is_err(), "{bad}");
        }
    }
}

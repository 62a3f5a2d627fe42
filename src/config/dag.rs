//! The stage DAG: `after:` edges, cycle detection, topological order and the
//! column check (every read has a producer upstream, one writer per column).

use std::collections::{HashMap, HashSet};

use super::StageSpec;
use crate::frames::ColumnSpec;
use crate::sources;
use crate::sources::{RouteKind, RouteSpec};
use crate::stages::Scope;
use crate::yaml::ConfigError;
use crate::yaml::{NodePath, YamlDoc};

/// Check the DAG and columns; push every problem to `errors`. Returns the
/// stages in execution order (declaration order among independent stages).
pub fn check(
    errors: &mut Vec<ConfigError>,
    doc: &YamlDoc,
    stages: Vec<(NodePath, StageSpec)>,
    routes: &[RouteSpec],
    broken: &HashSet<String>,
) -> Vec<StageSpec> {
    let index: HashMap<&str, usize> = stages.iter().enumerate().map(|(i, (_, s))| (s.id.as_str(), i)).collect();
    let mut deps: Vec<Vec<usize>> = vec![Vec::new(); stages.len()];
    for (i, (at, s)) in stages.iter().enumerate() {
        for (j, a) in s.after.iter().enumerate() {
            match index.get(a.as_str()) {
                Some(&k) if k == i => errors.push(doc.error(&at.key("after").index(j), format!("stage `{a}` cannot run after itself"))),
                Some(&k) => deps[i].push(k),
                None if broken.contains(a.as_str()) => {} // its own error is reported
                None => {
                    let known: Vec<&str> = stages.iter().map(|(_, s)| s.id.as_str()).collect();
                    errors.push(
                        doc.error(
                            &at.key("after").index(j),
                            format!("`after` names unknown stage `{a}`; stages are: {}", known.join(", ")),
                        ),
                    )
                }
            }
        }
    }
    if let Some(cycle) = find_cycle(&deps) {
        let names: Vec<&str> = cycle.iter().map(|&i| stages[i].1.id.as_str()).collect();
        errors.push(doc.error(&stages[cycle[0]].0.key("after"), format!("cyclic dependency in the chain [ {} ]", names.join(" -> "))));
        return stages.into_iter().map(|(_, s)| s).collect();
    }
    let order = topo_order(&deps);
    let ancestors = ancestors(&deps);
    // Stages downstream of one that failed to parse would report its columns as missing.
    let tainted: Vec<bool> = (0..stages.len())
        .map(|i| {
            broken.contains(&stages[i].1.id)
                || std::iter::once(i).chain(ancestors[i].iter().copied()).any(|k| stages[k].1.after.iter().any(|a| broken.contains(a)))
        })
        .collect();
    check_columns(errors, doc, &stages, &ancestors, routes, &tainted);
    check_driver_placement(errors, doc, &stages, &ancestors);
    let mut stages: Vec<Option<(NodePath, StageSpec)>> = stages.into_iter().map(Some).collect();
    order.into_iter().filter_map(|i| stages[i].take().map(|(_, s)| s)).collect()
}

/// The phase each stage runs in (stages in execution order): the finest of
/// its own [`Scope`] and its upstream stages' phases, where downstream of the
/// batched phase means per item (that phase runs the driver models only).
/// This is the one place that decides it; the runner and `ingest` schedule
/// by it.
pub fn phases(stages: &[StageSpec]) -> Vec<Scope> {
    let mut out: Vec<Scope> = Vec::with_capacity(stages.len());
    for s in stages {
        let upstream = s.after.iter().filter_map(|a| stages.iter().position(|x| &x.id == a)).filter(|&i| i < out.len()).map(|i| out[i]);
        let phase = match s.config.scope() {
            // Everything upstream of it is of scope `Route` (checked below).
            Scope::RouteDriverBatch => Scope::RouteDriverBatch,
            own => upstream.map(|u| if u == Scope::RouteDriverBatch { Scope::Item } else { u }).fold(own, Scope::max),
        };
        out.push(phase);
    }
    out
}

/// The driver stage runs batched between the route stages and the item
/// stages, so everything upstream of it must be of scope `Route`.
fn check_driver_placement(errors: &mut Vec<ConfigError>, doc: &YamlDoc, stages: &[(NodePath, StageSpec)], ancestors: &[HashSet<usize>]) {
    for (i, (at, s)) in stages.iter().enumerate() {
        if s.config.scope() != Scope::RouteDriverBatch {
            continue;
        }
        let mut anc: Vec<usize> = ancestors[i].iter().copied().collect();
        anc.sort();
        if let Some(&k) = anc.iter().find(|&&k| stages[k].1.config.scope() != Scope::Route) {
            errors.push(doc.error(
                &at.key("after"),
                format!(
                    "stage `{}` (type driver) runs once per route and driver, before the per-vehicle stages; it cannot come after stage `{}` (type {})",
                    s.id,
                    stages[k].1.id,
                    stages[k].1.config.type_name()
                ),
            ));
        }
    }
}

/// A cycle as a closed chain of indices (`a, b, a`), if there is one.
fn find_cycle(deps: &[Vec<usize>]) -> Option<Vec<usize>> {
    // 0 = unvisited, 1 = on the stack, 2 = done
    fn visit(i: usize, deps: &[Vec<usize>], state: &mut [u8], stack: &mut Vec<usize>) -> Option<Vec<usize>> {
        state[i] = 1;
        stack.push(i);
        for &d in &deps[i] {
            if state[d] == 1 {
                let start = stack.iter().position(|&x| x == d).unwrap_or(0);
                // Stack order is "depends on"; reverse it into data-flow order and
                // start at the earliest-declared stage so the message is stable.
                let mut chain: Vec<usize> = stack[start..].to_vec();
                chain.reverse();
                let first = (0..chain.len()).min_by_key(|&k| chain[k]).unwrap_or(0);
                chain.rotate_left(first);
                chain.push(chain[0]);
                return Some(chain);
            }
            if state[d] == 0 {
                if let Some(c) = visit(d, deps, state, stack) {
                    return Some(c);
                }
            }
        }
        stack.pop();
        state[i] = 2;
        None
    }
    let mut state = vec![0u8; deps.len()];
    for i in 0..deps.len() {
        if state[i] == 0 {
            if let Some(c) = visit(i, deps, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

/// Kahn's algorithm, always taking the earliest-declared ready stage.
fn topo_order(deps: &[Vec<usize>]) -> Vec<usize> {
    let n = deps.len();
    let mut done = vec![false; n];
    let mut order = Vec::with_capacity(n);
    while order.len() < n {
        let next = (0..n).find(|&i| !done[i] && deps[i].iter().all(|&d| done[d]));
        match next {
            Some(i) => {
                done[i] = true;
                order.push(i);
            }
            None => break, // unreachable after find_cycle
        }
    }
    order
}

fn ancestors(deps: &[Vec<usize>]) -> Vec<HashSet<usize>> {
    let n = deps.len();
    let mut out = vec![HashSet::new(); n];
    for (i, anc) in out.iter_mut().enumerate() {
        let mut stack = deps[i].clone();
        while let Some(d) = stack.pop() {
            if anc.insert(d) {
                stack.extend(deps[d].iter().copied());
            }
        }
    }
    out
}

fn check_columns(
    errors: &mut Vec<ConfigError>,
    doc: &YamlDoc,
    stages: &[(NodePath, StageSpec)],
    ancestors: &[HashSet<usize>],
    routes: &[RouteSpec],
    tainted: &[bool],
) {
    // One writer per column.
    let mut writer: HashMap<String, usize> = HashMap::new();
    for (i, (at, s)) in stages.iter().enumerate() {
        let mut clashes: Vec<(usize, ColumnSpec)> = Vec::new();
        for w in s.config.writes() {
            match writer.get(&w.key()) {
                Some(&j) => clashes.push((j, w)),
                None => {
                    writer.insert(w.key(), i);
                }
            }
        }
        if let Some(&(j, _)) = clashes.first() {
            errors.push(doc.error(
                &at.key("id"),
                format!("{} written by both `{}` and `{}`", list(clashes.iter().map(|(_, c)| c)), stages[j].1.id, s.id),
            ));
        }
    }
    // Every read has a producer: the route source, or a stage upstream.
    let mut kinds: Vec<&RouteKind> = Vec::new();
    for r in routes {
        if !kinds.iter().any(|k| k.is_map_route() == r.kind.is_map_route()) {
            kinds.push(&r.kind);
        }
    }
    for kind in kinds {
        let source_cols: Vec<ColumnSpec> = sources::produces(kind);
        let kind_name = sources::kind_name(kind);
        for (i, (at, s)) in stages.iter().enumerate() {
            if tainted[i] {
                continue;
            }
            let mut missing: Vec<ColumnSpec> = Vec::new();
            let mut hint: Vec<&str> = Vec::new();
            for r in s.config.reads() {
                let produced = source_cols
                    .iter()
                    .find(|c| c.key() == r.key())
                    .cloned()
                    .or_else(|| ancestors[i].iter().flat_map(|&a| stages[a].1.config.writes()).find(|c| c.key() == r.key()));
                match produced {
                    Some(p) if p.dtype != r.dtype || p.unit != r.unit => {
                        errors.push(doc.error(&at.key("id"), format!("stage `{}` reads {} but its producer gives {}", s.id, r, p)))
                    }
                    Some(_) => {}
                    None => {
                        if let Some(&w) = writer.get(&r.key()) {
                            if !hint.contains(&stages[w].1.id.as_str()) {
                                hint.push(&stages[w].1.id);
                            }
                        }
                        missing.push(r);
                    }
                }
            }
            if !missing.is_empty() {
                let hint = if hint.is_empty() {
                    String::new()
                } else {
                    format!("; written by {}: add to `after:`", hint.iter().map(|h| format!("`{h}`")).collect::<Vec<_>>().join(", "))
                };
                errors.push(doc.error(
                    &at.key("id"),
                    format!(
                        "stage `{}` reads {} but no {kind_name} source or stage before it produces {}{hint}",
                        s.id,
                        list(missing.iter()),
                        if missing.len() == 1 { "it" } else { "them" }
                    ),
                ));
            }
        }
    }
}

fn list<'a>(cols: impl Iterator<Item = &'a ColumnSpec>) -> String {
    let v: Vec<String> = cols.map(|c| c.to_string()).collect();
    if v.len() == 1 {
        format!("column {}", v[0])
    } else {
        format!("columns {}", v.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cycle_is_named_as_a_chain() {
        // a after c, b after a, c after b
        let deps = vec![vec![2], vec![0], vec![1]];
        let c = find_cycle(&deps).unwrap();
        assert_eq!(c.first(), c.last());
        assert_eq!(c.len(), 4);
    }

    #[test]
    fn topo_respects_dependencies_and_declaration_order() {
        let deps = vec![vec![1], vec![], vec![]];
        assert_eq!(topo_order(&deps), vec![1, 0, 2]);
    }

    #[test]
    fn a_route_stage_after_the_driver_runs_per_item() {
        use crate::stages::StageConfig;
        let spec = |id: &str, after: &[&str], config: StageConfig| StageSpec {
            id: id.into(),
            after: after.iter().map(|a| a.to_string()).collect(),
            config,
        };
        let kin = |profile: &str| StageConfig::Kinematics(serde_json::from_value(serde_json::json!({ "profile": profile })).unwrap());
        let stages = vec![
            spec("pid", &[], StageConfig::Pid(Default::default())),
            spec("kin_pid", &["pid"], kin("pid")),
            spec("driver", &["pid"], StageConfig::Driver(Default::default())),
            spec("kin_pred", &["driver"], kin("predicted")),
            spec("energy", &["kin_pid"], StageConfig::Energy(serde_json::from_value(serde_json::json!({})).unwrap())),
        ];
        assert_eq!(phases(&stages), vec![Scope::Route, Scope::Route, Scope::RouteDriverBatch, Scope::Item, Scope::Item]);
    }
}

//! The `stages:` section: each stage's typed parameters (the DAG is checked in `config::dag`).

use super::*;

/// The stages that parsed, and the ids of those that did not (so the DAG
/// check does not report follow-on errors about them).
pub(super) fn compile_stages(cx: &mut Ctx<'_>) -> (Vec<(NodePath, StageSpec)>, HashSet<String>) {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    let mut broken = HashSet::new();
    let valid: Vec<&str> = crate::stages::STAGE_TYPES.to_vec();
    for (at, v) in cx.seq("stages", true) {
        let errors_before = cx.errors.len();
        let id_hint = v.get("id").and_then(Value::as_str).map(str::to_string);
        let parsed = compile_stage(cx, &at, &v, &valid, &mut seen);
        match parsed {
            Some(s) if cx.errors.len() == errors_before => out.push((at, s)),
            Some(s) => {
                broken.insert(s.id.clone());
                out.push((at, s));
            }
            None => {
                broken.extend(id_hint);
            }
        }
    }
    (out, broken)
}

fn compile_stage(cx: &mut Ctx<'_>, at: &NodePath, v: &Value, valid: &[&str], seen: &mut HashSet<String>) -> Option<StageSpec> {
    let at = at.clone();
    let v = v.clone();
    {
        let ty = entry_type(cx, &at, &v, valid, "stage")?;
        let mut m = v.as_mapping().cloned().unwrap_or_default();
        let id = match m.remove("id") {
            Some(Value::String(s)) => s,
            Some(_) => {
                cx.err(&at.key("id"), "expected a string id");
                return None;
            }
            None => {
                cx.err(&at, "missing `id:`");
                return None;
            }
        };
        cx.check_id(&at.key("id"), &id, seen, "stage");
        m.remove("type");
        let after: Vec<String> = match m.remove("after") {
            None => Vec::new(),
            Some(a) => match cx.doc.deserialize(&a, &at.key("after")) {
                Ok(a) => a,
                Err(e) => {
                    cx.errors.push(e);
                    return None;
                }
            },
        };
        let config = match StageConfig::parse(&ty, cx.doc, Value::Mapping(m), &at) {
            Ok(c) => c,
            Err(e) => {
                cx.errors.push(e);
                return None;
            }
        };
        for (p, msg) in config.check() {
            let mut full = at.clone();
            full.0.extend(p.0);
            cx.err(&full, msg);
        }
        Some(StageSpec { id, after, config })
    }
}

/// Stages that rerun the PID on counterfactual routes (`attribution`,
/// `uncertainty`) run
/// it with the pipeline's own `pid` stage's parameters, so its tables exist
/// and its profile is the one they compare with; without a `pid` stage
/// they are an error at their `type:`.
pub(super) fn inherit_pid(cx: &mut Ctx<'_>, stages: &mut [(NodePath, StageSpec)]) {
    let pid = stages.iter().find_map(|(_, s)| match &s.config {
        StageConfig::Pid(p) => Some(p.clone()),
        _ => None,
    });
    for (at, s) in stages.iter_mut() {
        let (slot, ty) = match &mut s.config {
            StageConfig::Attribution(a) => (&mut a.pid, "attribution"),
            StageConfig::Uncertainty(u) => (&mut u.pid, "uncertainty"),
            _ => continue,
        };
        match &pid {
            Some(p) => *slot = p.clone(),
            None => cx.err(&at.key("type"), format!("an `{ty}` stage reruns the PID: the pipeline needs a `pid` stage")),
        }
    }
}

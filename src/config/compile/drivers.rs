//! The `drivers:` section, and the check that a `driver` stage and the drivers' models go together.

use super::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriver {
    id: String,
    /// ONNX driver model (the driver-model contract); run by a `driver` stage.
    model: Option<PathBuf>,
    /// More models of the same driver (restarts), for the uncertainty's
    /// model ensemble; run when the driver stage has `ensemble: true`.
    #[serde(default)]
    ensemble: Vec<PathBuf>,
}

pub(super) fn compile_drivers(cx: &mut Ctx<'_>, inputs: &mut Vec<InputFile>) -> Vec<(NodePath, DriverSpec)> {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for (at, v) in cx.seq("drivers", false) {
        let Some(d) = cx.ok(cx.doc.deserialize::<RawDriver>(&v, &at)) else { continue };
        cx.check_id(&at.key("id"), &d.id, &mut seen, "driver");
        let model = d.model.as_ref().map(|m| cx.resolve(m));
        if let (Some(raw), Some(m)) = (&d.model, &model) {
            if m.is_file() {
                inputs.push(InputFile { role: format!("driver_model:{}", d.id), path: m.clone() });
            } else {
                cx.err(&at.key("model"), format!("driver model file `{}` not found (at {})", raw.display(), m.display()));
            }
        }
        let mut ensemble = Vec::new();
        for (k, raw) in d.ensemble.iter().enumerate() {
            let m = cx.resolve(raw);
            if m.is_file() {
                inputs.push(InputFile { role: format!("driver_ensemble:{}:{k}", d.id), path: m.clone() });
            } else {
                cx.err(&at.key("ensemble").index(k), format!("ensemble model file `{}` not found (at {})", raw.display(), m.display()));
            }
            ensemble.push(m);
        }
        if !d.ensemble.is_empty() && d.model.is_none() {
            cx.err(
                &at.key("ensemble"),
                format!("driver `{}` has `ensemble:` models but no `model:` (the ensemble is the model and these)", d.id),
            );
        }
        out.push((at, DriverSpec { id: d.id, model, ensemble }));
    }
    out
}

/// A driver stage's `reference_driver:` must name one of the drivers (said
/// at the stage's key; the stages still in file order, with their paths).
pub(super) fn check_reference_driver(cx: &mut Ctx<'_>, drivers: &[(NodePath, DriverSpec)], stages: &[(NodePath, StageSpec)]) {
    for (at, s) in stages {
        let StageConfig::Driver(dp) = &s.config else { continue };
        if let Some(r) = dp.reference_driver.as_ref().filter(|r| !drivers.iter().any(|(_, d)| &d.id == *r)) {
            let ids: Vec<&str> = drivers.iter().map(|(_, d)| d.id.as_str()).collect();
            cx.err(&at.key("reference_driver"), format!("`reference_driver: {r}` is not one of the drivers ({})", ids.join(", ")));
        }
    }
}

/// A `driver` stage needs a model for every driver; a model needs a `driver`
/// stage (not said when a stage failed to parse: it may be that one).
pub(super) fn check_driver_models(cx: &mut Ctx<'_>, drivers: &[(NodePath, DriverSpec)], stages: &[StageSpec], some_unparsed: bool) {
    let stage = stages.iter().find(|s| matches!(s.config, StageConfig::Driver(_)));
    match stage {
        Some(st) if drivers.is_empty() => {
            cx.err(&NodePath::root(), format!("stage `{}` (type driver) needs `drivers:`, each with a `model:`", st.id))
        }
        Some(st) => {
            for (at, d) in drivers.iter().filter(|(_, d)| d.model.is_none()) {
                cx.err(at, format!("driver `{}` has no `model:`; stage `{}` (type driver) needs one per driver", d.id, st.id));
            }
            let runs_ensemble = matches!(&st.config, StageConfig::Driver(dp) if dp.ensemble);
            for (at, d) in drivers.iter().filter(|(_, d)| d.model.is_some()) {
                if runs_ensemble && d.ensemble.is_empty() {
                    cx.err(at, format!(
                        "driver `{}` has no `ensemble:` models; stage `{}` has `ensemble: true`, which runs at least one more model per driver (train them with `bev-batch train --seed N`)",
                        d.id, st.id
                    ));
                } else if !runs_ensemble && !d.ensemble.is_empty() {
                    cx.err(
                        &at.key("ensemble"),
                        format!(
                            "driver `{}` has `ensemble:` models but stage `{}` does not run them (give it `ensemble: true`)",
                            d.id, st.id
                        ),
                    );
                }
            }
        }
        None if some_unparsed => {}
        None => {
            for (at, d) in drivers.iter().filter(|(_, d)| d.model.is_some()) {
                cx.err(
                    &at.key("model"),
                    format!("driver `{}` has a model but no stage of type `driver` runs it (add one after `pid`)", d.id),
                );
            }
        }
    }
}

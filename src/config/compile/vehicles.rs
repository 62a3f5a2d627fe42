//! The `vehicles:` section: presets and vehicle files, with per-pipeline overrides merged over them.

use super::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVehicle {
    id: String,
    preset: Option<String>,
    path: Option<PathBuf>,
    /// Overrides merged into the vehicle file before it is checked.
    #[serde(default)]
    set: Mapping,
}

pub(super) fn compile_vehicles(cx: &mut Ctx<'_>, inputs: &mut Vec<InputFile>) -> Vec<VehicleSpec> {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for (at, v) in cx.seq("vehicles", true) {
        let Some(raw) = cx.ok(cx.doc.deserialize::<RawVehicle>(&v, &at)) else { continue };
        cx.check_id(&at.key("id"), &raw.id, &mut seen, "vehicle");
        let (vdoc, origin) = match (&raw.preset, &raw.path) {
            (Some(p), None) => match vehicle::preset_text(p) {
                Some(text) => {
                    let origin = format!("preset:{p}");
                    (YamlDoc::parse(Path::new(&origin), text), origin)
                }
                None => {
                    let names: Vec<&str> = vehicle::PRESETS.iter().map(|(n, _)| *n).collect();
                    cx.err(&at.key("preset"), format!("unknown vehicle preset `{p}`; presets are: {}", names.join(", ")));
                    continue;
                }
            },
            (None, Some(p)) => {
                let f = cx.resolve(p);
                inputs.push(InputFile { role: format!("vehicle:{}", raw.id), path: f.clone() });
                (YamlDoc::load(&f), f.display().to_string())
            }
            _ => {
                cx.err(&at, "a vehicle needs exactly one of `preset:` or `path:`");
                continue;
            }
        };
        let mut vdoc = match vdoc {
            Ok(d) => d,
            Err(e) => {
                cx.errors.push(e);
                continue;
            }
        };
        if !vdoc.value.is_mapping() {
            let what = if vdoc.value.is_null() { "the file is empty" } else { "this is not a mapping" };
            let e = vdoc.error(
                &NodePath::root(),
                format!("{what}; expected vehicle parameters (name, mass_kg, drag_coefficient, …, battery_capacity_wh)"),
            );
            cx.errors.push(e);
            continue;
        }
        // Overrides: each key must exist in the file; errors about it point at `set:`.
        let mut overridden: Vec<String> = Vec::new();
        if let Some(base) = vdoc.value.as_mapping_mut() {
            for (k, val) in &raw.set {
                let key = k.as_str().unwrap_or_default().to_string();
                if !base.contains_key(k) && !matches!(key.as_str(), "regen_eta_max" | "sources" | "ambient_temperature_c" | "hvac_curve") {
                    let e = cx.doc.key_error(&at.key("set").key(&key), format!("`{key}` is not a vehicle parameter of {origin}"));
                    cx.errors.push(e);
                    continue;
                }
                merge(base, k.clone(), val.clone());
                overridden.push(key);
            }
        }
        let relocate = |cx: &mut Ctx<'_>, path: &NodePath, msg: String, vdoc: &YamlDoc| match path.0.first() {
            Some(crate::yaml::Seg::Key(k)) if overridden.contains(k) => {
                let mut p = at.key("set");
                p.0.extend(path.0.iter().cloned());
                cx.err(&p, msg);
            }
            _ => cx.errors.push(vdoc.error(path, msg)),
        };
        let veh: Vehicle = match crate::yaml::deserialize_with_path(&vdoc, vdoc.value.clone(), &NodePath::root()) {
            Ok(v) => v,
            Err((p, msg)) => {
                relocate(cx, &p, msg, &vdoc);
                continue;
            }
        };
        for (p, msg) in veh.check() {
            relocate(cx, &p, msg, &vdoc);
        }
        vdoc.value = Value::Null;
        out.push(VehicleSpec { id: raw.id, origin, vehicle: veh });
    }
    out
}

/// Merge `val` into `base[k]`, recursing into mappings so `rolling: {c1: …}` keeps `cr`.
fn merge(base: &mut Mapping, k: Value, val: Value) {
    match (base.get_mut(&k), val) {
        (Some(Value::Mapping(b)), Value::Mapping(o)) => {
            for (kk, vv) in o {
                merge(b, kk, vv);
            }
        }
        (_, val) => {
            base.insert(k, val);
        }
    }
}

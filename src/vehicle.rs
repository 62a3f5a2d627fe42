//! Vehicle parameters for the VT-CPEM energy model.
//!
//! Files use SI units with unit-suffixed keys (FASTSim style). The one unit
//! that public VT-CPEM codes disagree on — the speed in the `c1` rolling term —
//! is a required, explicit key. Presets ship in `data/vehicles/` and are also
//! compiled into the binary so `preset: nissan_leaf_2016` works anywhere.

use serde::{Deserialize, Serialize};

use crate::yaml::NodePath;

/// Unit of the speed in the `c1` term of `Cr/1000 · (c1·v + c2)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SpeedUnit {
    /// km/h — Rakha's form, used by Fiori et al. (2016).
    Kph,
    /// m/s.
    Mps,
}

impl SpeedUnit {
    /// Factor turning m/s into this unit.
    pub fn from_mps(self) -> f64 {
        match self {
            SpeedUnit::Kph => 3.6,
            SpeedUnit::Mps => 1.0,
        }
    }
}

/// Rolling resistance constants: `F_r = m·g·cosθ · Cr/1000 · (c1·v + c2)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rolling {
    pub cr: f64,
    pub c1: f64,
    pub c2: f64,
    pub c1_speed_unit: SpeedUnit,
}

/// A BEV as VT-CPEM sees it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vehicle {
    pub name: String,
    /// Citations for the parameter values.
    #[serde(default)]
    pub sources: Vec<String>,
    pub mass_kg: f64,
    pub drag_coefficient: f64,
    pub frontal_area_m2: f64,
    pub rolling: Rolling,
    pub air_density_kg_m3: f64,
    pub gravity_mps2: f64,
    pub eta_driveline: f64,
    pub eta_motor: f64,
    pub eta_battery: f64,
    /// α in η_rb = exp(−α/|a|), m/s².
    pub regen_alpha_mps2: f64,
    /// Upper clamp of η_rb; 1.0 where the source gives none.
    #[serde(default = "one")]
    pub regen_eta_max: f64,
    pub aux_power_w: f64,
    pub battery_capacity_wh: f64,
}

fn one() -> f64 {
    1.0
}

/// Built-in presets: (name, YAML text).
pub const PRESETS: &[(&str, &str)] = &[
    ("nissan_leaf_2016", include_str!("../data/vehicles/nissan_leaf_2016.yaml")),
    ("chevrolet_bolt_2017", include_str!("../data/vehicles/chevrolet_bolt_2017.yaml")),
    ("tesla_model3_sr_2019", include_str!("../data/vehicles/tesla_model3_sr_2019.yaml")),
];

/// The YAML text of a preset.
pub fn preset_text(name: &str) -> Option<&'static str> {
    PRESETS.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

impl Vehicle {
    /// Physical-range checks. Each problem comes with the path of its key.
    pub fn check(&self) -> Vec<(NodePath, String)> {
        let mut errs = Vec::new();
        let r = NodePath::root();
        let positive = |key: &str, v: f64, errs: &mut Vec<(NodePath, String)>| {
            if !(v.is_finite() && v > 0.0) {
                errs.push((r.key(key), format!("expected a finite number > 0, found {v}")));
            }
        };
        positive("mass_kg", self.mass_kg, &mut errs);
        positive("frontal_area_m2", self.frontal_area_m2, &mut errs);
        positive("air_density_kg_m3", self.air_density_kg_m3, &mut errs);
        positive("gravity_mps2", self.gravity_mps2, &mut errs);
        positive("battery_capacity_wh", self.battery_capacity_wh, &mut errs);
        positive("regen_alpha_mps2", self.regen_alpha_mps2, &mut errs);
        let nonneg = |key: NodePath, v: f64, errs: &mut Vec<(NodePath, String)>| {
            if !(v.is_finite() && v >= 0.0) {
                errs.push((key, format!("expected a finite number ≥ 0, found {v}")));
            }
        };
        // Beyond these a value is a unit slip (g for kg, kWh for Wh), not a car.
        for (key, v, max, unit) in [
            ("mass_kg", self.mass_kg, 100_000.0, "kg"),
            ("frontal_area_m2", self.frontal_area_m2, 50.0, "m²"),
            ("battery_capacity_wh", self.battery_capacity_wh, 10_000_000.0, "Wh"),
            ("aux_power_w", self.aux_power_w, 1_000_000.0, "W"),
            ("drag_coefficient", self.drag_coefficient, 5.0, ""),
        ] {
            if v.is_finite() && v > max {
                errs.push((r.key(key), format!("{v} is above {max} {unit}; check the unit")));
            }
        }
        nonneg(r.key("drag_coefficient"), self.drag_coefficient, &mut errs);
        nonneg(r.key("aux_power_w"), self.aux_power_w, &mut errs);
        nonneg(r.key("rolling").key("cr"), self.rolling.cr, &mut errs);
        nonneg(r.key("rolling").key("c1"), self.rolling.c1, &mut errs);
        nonneg(r.key("rolling").key("c2"), self.rolling.c2, &mut errs);
        for (key, v) in [("eta_driveline", self.eta_driveline), ("eta_motor", self.eta_motor), ("eta_battery", self.eta_battery)] {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                errs.push((r.key(key), format!("an efficiency must be in (0, 1], found {v}")));
            }
        }
        if !(self.regen_eta_max.is_finite() && (0.0..=1.0).contains(&self.regen_eta_max)) {
            errs.push((r.key("regen_eta_max"), format!("must be in [0, 1], found {}", self.regen_eta_max)));
        }
        errs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_check() {
        for (name, text) in PRESETS {
            let v: Vehicle = serde_norway::from_str(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(v.check().is_empty(), "{name}: {:?}", v.check());
            assert!(!v.sources.is_empty(), "{name} must cite its sources");
        }
    }

    #[test]
    fn leaf_matches_recipes() {
        let v: Vehicle = serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap();
        assert_eq!(v.mass_kg, 1521.0);
        assert_eq!(v.rolling.c1_speed_unit, SpeedUnit::Kph);
        assert_eq!(v.battery_capacity_wh, 24000.0);
    }
}

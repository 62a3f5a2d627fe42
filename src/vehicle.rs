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
    /// Ambient temperature the vehicle drives in, °C. Unset: `aux_power_w`
    /// and `air_density_kg_m3` as given (no climate). Set, the auxiliary
    /// load gains the cabin's heating or cooling power at that temperature
    /// ([`Vehicle::hvac_power_w`]) and the air density scales with it. A
    /// route's own temperature (source property or weather table) wins.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambient_temperature_c: Option<f64>,
    /// Heating/cooling power by ambient temperature, `[[temperature_c,
    /// power_w], …]` in increasing temperature, linear between points and
    /// held beyond the ends; [`DEFAULT_HVAC_CURVE`] when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hvac_curve: Option<Vec<[f64; 2]>>,
}

fn one() -> f64 {
    1.0
}

/// Cabin heating/cooling power (W, at the battery terminals, on top of
/// `aux_power_w`) against ambient temperature (°C), for a compact BEV with a
/// resistive heater keeping the cabin at about 21 °C. Derived from:
/// Argonne APRF testing of the 2012 Nissan Leaf (Lohse-Busch et al., AVTA,
/// 2013): at −7 °C (20 °F) the 5 kW heater draws about 3 kW once the cabin is
/// warm; AAA, "Electric Vehicle Range Testing" (2019): at 35 °C (95 °F) the air
/// conditioning costs 13 points of range beyond the 4 % of the heat itself,
/// about 1 kW in the urban cycles. No load inside 18–24 °C; the heater's
/// 5 kW rating caps the cold end. docs/energy-model.md, "Climate".
pub const DEFAULT_HVAC_CURVE: &[[f64; 2]] = &[[-25.0, 5000.0], [-7.0, 3000.0], [18.0, 0.0], [24.0, 0.0], [35.0, 1000.0], [45.0, 1900.0]];

/// The temperature the vehicle files' `air_density_kg_m3` holds at: the ISA
/// sea-level 15 °C (1.2256 kg/m³, the Leaf's VT-CPEM value), °C.
pub const AIR_DENSITY_REF_C: f64 = 15.0;

/// Linear interpolation in `curve` (increasing x), held beyond the ends.
fn interpolate(curve: &[[f64; 2]], x: f64) -> f64 {
    match curve.iter().position(|p| p[0] > x) {
        None => curve.last().map_or(0.0, |p| p[1]),
        Some(0) => curve[0][1],
        Some(i) => {
            let ([x0, y0], [x1, y1]) = (curve[i - 1], curve[i]);
            y0 + (y1 - y0) * (x - x0) / (x1 - x0)
        }
    }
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
    /// Heating/cooling power at ambient `temperature_c`, W.
    pub fn hvac_power_w(&self, temperature_c: f64) -> f64 {
        interpolate(self.hvac_curve.as_deref().unwrap_or(DEFAULT_HVAC_CURVE), temperature_c)
    }

    /// The vehicle as the energy model sees it at ambient `temperature_c`
    /// (or at its own `ambient_temperature_c` when `None`): auxiliaries plus
    /// the cabin's heating or cooling, and the air density of an ideal gas
    /// at that temperature (ρ ∝ 1/T). Without any temperature, itself.
    pub fn at_ambient(&self, temperature_c: Option<f64>) -> Vehicle {
        let mut v = self.clone();
        if let Some(t) = temperature_c.or(self.ambient_temperature_c) {
            v.aux_power_w += self.hvac_power_w(t);
            v.air_density_kg_m3 *= (273.15 + AIR_DENSITY_REF_C) / (273.15 + t);
            v.ambient_temperature_c = Some(t);
        }
        v
    }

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
        if let Some(t) = self.ambient_temperature_c {
            if !(t.is_finite() && (-60.0..=60.0).contains(&t)) {
                errs.push((r.key("ambient_temperature_c"), format!("expected −60…60 °C, found {t}")));
            }
        }
        if let Some(c) = &self.hvac_curve {
            let k = r.key("hvac_curve");
            if c.is_empty() {
                errs.push((k.clone(), "expected at least one [temperature_c, power_w] point".into()));
            }
            for (i, p) in c.iter().enumerate() {
                if !(p[0].is_finite() && p[1].is_finite() && p[1] >= 0.0) {
                    errs.push((k.index(i), format!("expected a finite temperature and a power ≥ 0 W, found {p:?}")));
                } else if i > 0 && p[0] <= c[i - 1][0] {
                    errs.push((k.index(i), format!("temperatures must increase: {} after {}", p[0], c[i - 1][0])));
                }
            }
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
    fn colder_and_hotter_than_comfortable_cost_more_auxiliary_power() {
        let v: Vehicle = serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap();
        assert_eq!(v.at_ambient(None), v, "no temperature, no change");
        let aux = |t: f64| v.at_ambient(Some(t)).aux_power_w;
        assert_eq!(aux(21.0), v.aux_power_w);
        let mut prev = f64::INFINITY;
        for t in [-30.0, -20.0, -10.0, 0.0, 10.0, 18.0] {
            assert!(aux(t) <= prev && aux(t) > v.aux_power_w - 1e-9, "{t} °C: {}", aux(t));
            prev = aux(t);
        }
        assert!(aux(-10.0) > aux(0.0) && aux(35.0) > aux(30.0) && aux(30.0) > aux(24.0));
        assert!((aux(-7.0) - v.aux_power_w - 3000.0).abs() < 1e-9);
        // Denser when cold.
        assert!(v.at_ambient(Some(-10.0)).air_density_kg_m3 > v.air_density_kg_m3);
        assert!((v.at_ambient(Some(AIR_DENSITY_REF_C)).air_density_kg_m3 - v.air_density_kg_m3).abs() < 1e-12);
        // A vehicle's own curve, and its own temperature, are used.
        let mut w = v.clone();
        w.hvac_curve = Some(vec![[0.0, 100.0], [10.0, 0.0]]);
        w.ambient_temperature_c = Some(5.0);
        assert!((w.at_ambient(None).aux_power_w - v.aux_power_w - 50.0).abs() < 1e-9);
        assert!(w.check().is_empty());
        w.hvac_curve = Some(vec![[10.0, 0.0], [0.0, 100.0]]);
        assert!(w.check().iter().any(|(k, m)| k.to_string().contains("hvac_curve") && m.contains("increase")), "{:?}", w.check());
    }

    #[test]
    fn leaf_matches_recipes() {
        let v: Vehicle = serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap();
        assert_eq!(v.mass_kg, 1521.0);
        assert_eq!(v.rolling.c1_speed_unit, SpeedUnit::Kph);
        assert_eq!(v.battery_capacity_wh, 24000.0);
    }
}

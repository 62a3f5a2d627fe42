//! Whether the drives' spread is as wide as the trips': `evaluate`'s table
//! of the drawn profiles' P10–P90 (the uncertainty stage's band, from the
//! same drives) against the true trips. A band a user reads as "8 trips in
//! 10 land here" has to hold 8 in 10 of the recorded trips; one that holds
//! 3 says how much of the trip-to-trip spread the drives leave out.
//!
//! The drives vary what `evaluate` draws: which lights are red, each
//! stop's braking and pulling away, the standing; the band beside them
//! draws the model's route error too (`bev_batch.route_error`, learned on
//! the driver's validation trips, else the prior a fine-tuned model holds),
//! as the uncertainty stage does. Neither
//! draws the auxiliaries or the payload (which the uncertainty stage draws
//! as well, and a recorded trip does not vary).

use std::fmt::Write as _;

use super::evaluate::{reference_of, ProfileMetrics, TripEval};
use crate::stages::uncertainty::{mean_sd, quantile};

/// The drawn profiles the table scores.
const DRAWN: [&str; 2] = ["personalized", "generic"];

/// P10, P50 and P90 of a trip's drives' Wh/km, as the uncertainty stage
/// takes them (linear between order statistics); `None` below two drives.
pub fn band(drives_wh_per_km: &[f64]) -> Option<[f64; 3]> {
    if drives_wh_per_km.len() < 2 {
        return None;
    }
    let mut v = drives_wh_per_km.to_vec();
    v.sort_by(f64::total_cmp);
    Some([0.1, 0.5, 0.9].map(|q| quantile(&v, q)))
}

/// One driver's and profile's calibration over their trips.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Calibration {
    pub trips: usize,
    /// Shares of the trips whose reference Wh/km lies below P10, inside
    /// P10–P90 and above P90 of their drives.
    pub below: f64,
    pub inside: f64,
    pub above: f64,
    /// Median over the trips of (P90 − P10) / the drives' mean, %.
    pub width_pct: f64,
    /// The s.d. over the trips of (reference − the drives' mean) / the
    /// drives' s.d.: 1 when the drives spread as the trips do, the factor
    /// a band would have to widen by otherwise.
    pub z_sd: f64,
}

/// Which spread of a trip's drives [`calibration`] reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Spread {
    /// The drives as drawn (`ProfileMetrics::drives_wh_per_km`).
    Drives,
    /// The drives with the model's route error (`banded_wh_per_km`).
    WithRouteError,
}

/// The calibration of `profile`'s drives (`spread`) for `driver`'s trips;
/// `None` without a trip of two drives or more.
pub fn calibration(rows: &[TripEval], driver: &str, profile: &str, spread: Spread) -> Option<Calibration> {
    let (mut below, mut inside, mut above, mut widths, mut z) = (0usize, 0usize, 0usize, Vec::new(), Vec::new());
    for r in rows.iter().filter(|r| r.driver == driver) {
        let Some(m) = r.profiles.get(profile) else { continue };
        let drives = match spread {
            Spread::Drives => &m.drives_wh_per_km,
            Spread::WithRouteError => &m.banded_wh_per_km,
        };
        let Some([p10, _, p90]) = band(drives) else { continue };
        let truth = r.profiles[reference_of(m)].wh_per_km;
        let (mean, sd) = mean_sd(drives);
        match truth {
            t if t < p10 => below += 1,
            t if t > p90 => above += 1,
            _ => inside += 1,
        }
        widths.push((p90 - p10) / mean * 100.0);
        // Drives that do not differ (no signal on the route) differ by
        // rounding only: no s.d. to measure the error in.
        if sd > 1e-9 * mean.abs() {
            z.push((truth - mean) / sd);
        }
    }
    let trips = below + inside + above;
    if trips == 0 {
        return None;
    }
    widths.sort_by(f64::total_cmp);
    let z_sd = if z.len() > 1 { mean_sd(&z).1 } else { f64::NAN };
    let share = |k: usize| k as f64 / trips as f64;
    Some(Calibration { trips, below: share(below), inside: share(inside), above: share(above), width_pct: quantile(&widths, 0.5), z_sd })
}

/// The table, per driver and drawn profile: the drives alone, then with
/// the model's route error (`ProfileMetrics::route_error`).
pub fn report(rows: &[TripEval]) -> String {
    let drivers: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.driver.as_str()).collect();
    let mut md = String::from(
        "\nHow wide the drives spread against the true trips: the share of the trips whose recorded Wh/km lies below the P10 of their drives, \
         inside P10–P90 and above P90 (10 / 80 / 10 % if the band held all of the trip-to-trip spread), the band's median width \
         (P90 − P10, % of the drives' mean) and the s.d. of (recorded − the drives' mean) / the drives' s.d. (1 when they spread as the trips do). \
         The drives vary which lights are red, each stop's braking and pulling away, and the standing; with the route error, each drive is also \
         × the model's error on a route drawn as the uncertainty stage draws it (`bev_batch.route_error`, learned on the driver's validation trips \
         by `bev-batch route-error`, else the route error of the model a fine-tuned model started from, named; at the length it was measured on, and on each trip at its own: `RouteError::rel_sd_at`). Neither has the auxiliaries and the payload, which the uncertainty stage draws as well.\n\n",
    );
    let _ = writeln!(
        md,
        "| driver | profile | trips | route error | inside P10–P90: drives alone | below / inside / above, with the route error | band width: drives alone / with it | s.d. of the error in the band's s.d.: drives alone / with it |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for d in &drivers {
        for name in DRAWN {
            let (Some(c), Some(w)) = (calibration(rows, d, name, Spread::Drives), calibration(rows, d, name, Spread::WithRouteError))
            else {
                continue;
            };
            let sd = rows.iter().find(|r| r.driver == *d).and_then(|r| r.profiles.get(name)).map_or("none".to_string(), label);
            let _ = writeln!(
                md,
                "| {d} | {name} | {} | {sd} | {:.0} % | {:.0} / {:.0} / {:.0} % | {:.1} / {:.1} % | {} / {} |",
                c.trips,
                c.inside * 100.0,
                w.below * 100.0,
                w.inside * 100.0,
                w.above * 100.0,
                c.width_pct,
                w.width_pct,
                one_place(c.z_sd),
                one_place(w.z_sd)
            );
        }
    }
    md
}

/// The band table's "route error" cell: the one drawn, at the length it was
/// measured on, and whose it is when another model's (the prior of a
/// fine-tuned model not measured yet) or padded with it.
fn label(m: &ProfileMetrics) -> String {
    let Some(r) = &m.route_error else { return "none".into() };
    let at = format!("{:.1} % at {:.1} km", r.wh_per_km_rel_sd * 100.0, r.km);
    match (&m.route_error_of, r.prior_trips) {
        (Some(of), _) => format!("{at} ({of}'s)"),
        (None, 0) => at,
        (None, k) => format!("{at} ({} trips + {k} of the prior's)", r.trips),
    }
}

/// `x` to one place, "–" for none (drives that do not differ).
fn one_place(x: f64) -> String {
    if x.is_nan() {
        "–".to_string()
    } else {
        format!("{x:.1}")
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::collections::BTreeMap;

    use super::*;

    /// Driver `d`'s trip `k`: recorded `truth`, personalized `drives`, and
    /// those twice as far from their mean with a 5 % route error.
    pub(crate) fn trip(k: usize, truth: f64, drives: Vec<f64>) -> TripEval {
        let mut profiles = BTreeMap::new();
        profiles.insert("recorded_time", ProfileMetrics { wh_per_km: truth, ..Default::default() });
        let mean = drives.iter().sum::<f64>() / drives.len() as f64;
        // With the route error: twice as far from the mean.
        let banded = drives.iter().map(|d| mean + 2.0 * (d - mean)).collect();
        let route_error = Some(crate::driver::contract::RouteError {
            trips: 30,
            drivers: vec!["d".into()],
            vehicle: "leaf".into(),
            wh_per_km_rel_sd: 0.05,
            km: 1.0,
            prior_trips: 0,
        });
        profiles.insert(
            "personalized",
            ProfileMetrics {
                wh_per_km: mean,
                drives_wh_per_km: drives,
                banded_wh_per_km: banded,
                route_error,
                recorded_base: true,
                ..Default::default()
            },
        );
        TripEval { driver: "d".into(), trip: format!("t{k}"), distance_km: 1.0, log_period_s: 1.0, profiles, draws: 11, stops: None }
    }

    /// Drives 140…160 Wh/km: P10 142, P90 158. A trip at 150 is inside,
    /// one at 141 below, one at 170 above; the width is 16 / 150.
    #[test]
    fn the_true_trips_are_placed_against_their_drives_band() {
        let drives: Vec<f64> = (0..=10).map(|k| 140.0 + 2.0 * k as f64).collect();
        assert_eq!(band(&drives), Some([142.0, 150.0, 158.0]));
        assert_eq!(band(&[150.0]), None);
        let rows = [trip(0, 150.0, drives.clone()), trip(1, 141.0, drives.clone()), trip(2, 170.0, drives.clone()), trip(3, 155.0, drives)];
        let c = calibration(&rows, "d", "personalized", Spread::Drives).unwrap();
        assert_eq!((c.trips, c.below, c.inside, c.above), (4, 0.25, 0.5, 0.25));
        assert!((c.width_pct - 16.0 / 150.0 * 100.0).abs() < 1e-9, "{c:?}");
        // The drives' s.d. is √44 (Σ (2k − 10)² / 10); the errors 0, −9, +20, +5 in it spread by their s.d.
        let z: Vec<f64> = [0.0, -9.0, 20.0, 5.0].iter().map(|e| e / 44f64.sqrt()).collect();
        let m = z.iter().sum::<f64>() / 4.0;
        let sd = (z.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 3.0).sqrt();
        assert!((c.z_sd - sd).abs() < 1e-9, "{c:?}");
        assert!(calibration(&rows, "d", "generic", Spread::Drives).is_none());
        // With the route error, P10 134 and P90 166: only the trip at 170 is outside.
        let w = calibration(&rows, "d", "personalized", Spread::WithRouteError).unwrap();
        assert_eq!((w.trips, w.below, w.inside, w.above), (4, 0.0, 0.75, 0.25));
        assert!((w.width_pct - 32.0 / 150.0 * 100.0).abs() < 1e-9 && (w.z_sd - c.z_sd / 2.0).abs() < 1e-9, "{w:?}");
        // Drives that differ by rounding alone (a route with no signal) have no s.d. to measure in.
        let flat = [trip(0, 150.0, vec![150.0, 150.0 + 1e-12]), trip(1, 151.0, vec![150.0, 150.0 + 1e-12])];
        assert!(calibration(&flat, "d", "personalized", Spread::Drives).unwrap().z_sd.is_nan());
        let md = report(&rows);
        assert!(md.contains("| d | personalized | 4 | 5.0 % at 1.0 km | 50 % | 0 / 75 / 25 % | 10.7 / 21.3 % |"), "{md}");
        // Another model's (a fine-tuned model's prior), or padded with it: said.
        let mut of = rows.clone();
        for r in of.iter_mut() {
            r.profiles.get_mut("personalized").unwrap().route_error_of = Some("generic.onnx".into());
        }
        assert!(report(&of).contains("| d | personalized | 4 | 5.0 % at 1.0 km (generic.onnx's) | 50 % |"), "{}", report(&of));
        for r in of.iter_mut() {
            let m = r.profiles.get_mut("personalized").unwrap();
            m.route_error_of = None;
            let r = m.route_error.as_mut().unwrap();
            (r.trips, r.prior_trips) = (2, 3);
        }
        assert!(report(&of).contains("| 5.0 % at 1.0 km (2 trips + 3 of the prior's) |"), "{}", report(&of));
    }
}

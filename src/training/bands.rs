//! Whether the drives' spread is as wide as the trips': `evaluate`'s table
//! of the drawn profiles' P10–P90 (the uncertainty stage's band, from the
//! same drives) against the true trips. A band a user reads as "8 trips in
//! 10 land here" has to hold 8 in 10 of the recorded trips; one that holds
//! 3 says how much of the trip-to-trip spread the drives leave out.
//!
//! The drives vary what `evaluate` draws: which lights are red, each
//! stop's braking and pulling away, the standing. Not the model's error on
//! the moving profile, and not the auxiliaries or the payload (which the
//! uncertainty stage draws as well).

use std::fmt::Write as _;

use super::evaluate::{reference_of, TripEval};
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

/// The calibration of `profile`'s drives for `driver`'s trips; `None`
/// without a trip of two drives or more.
pub fn calibration(rows: &[TripEval], driver: &str, profile: &str) -> Option<Calibration> {
    let (mut below, mut inside, mut above, mut widths, mut z) = (0usize, 0usize, 0usize, Vec::new(), Vec::new());
    for r in rows.iter().filter(|r| r.driver == driver) {
        let Some(m) = r.profiles.get(profile) else { continue };
        let Some([p10, _, p90]) = band(&m.drives_wh_per_km) else { continue };
        let truth = r.profiles[reference_of(m)].wh_per_km;
        let (mean, sd) = mean_sd(&m.drives_wh_per_km);
        match truth {
            t if t < p10 => below += 1,
            t if t > p90 => above += 1,
            _ => inside += 1,
        }
        widths.push((p90 - p10) / mean * 100.0);
        if sd > 0.0 {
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

/// The table, per driver and drawn profile.
pub fn report(rows: &[TripEval]) -> String {
    let drivers: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.driver.as_str()).collect();
    let mut md = String::from(
        "\nHow wide the drives spread against the true trips: the share of the trips whose recorded Wh/km lies below the P10 of their drives, \
         inside P10–P90 and above P90 (10 / 80 / 10 % if the drives held all of the trip-to-trip spread), the band's median width \
         (P90 − P10, % of the drives' mean) and the s.d. of (recorded − the drives' mean) / the drives' s.d. (1 when they spread as the trips do). \
         The drives vary which lights are red, each stop's braking and pulling away, and the standing; not the model's error on the moving profile, \
         nor the auxiliaries and the payload, which the uncertainty stage draws as well.\n\n",
    );
    let _ = writeln!(
        md,
        "| driver | profile | trips | below P10 | inside P10–P90 | above P90 | band width | s.d. of the error in drives' s.d. |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for d in &drivers {
        for name in DRAWN {
            let Some(c) = calibration(rows, d, name) else { continue };
            let _ = writeln!(
                md,
                "| {d} | {name} | {} | {:.0} % | {:.0} % | {:.0} % | {:.1} % | {:.1} |",
                c.trips,
                c.below * 100.0,
                c.inside * 100.0,
                c.above * 100.0,
                c.width_pct,
                c.z_sd
            );
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::training::evaluate::ProfileMetrics;

    fn trip(k: usize, truth: f64, drives: Vec<f64>) -> TripEval {
        let mut profiles = BTreeMap::new();
        profiles.insert("recorded_time", ProfileMetrics { wh_per_km: truth, ..Default::default() });
        let mean = drives.iter().sum::<f64>() / drives.len() as f64;
        profiles.insert(
            "personalized",
            ProfileMetrics { wh_per_km: mean, drives_wh_per_km: drives, recorded_base: true, ..Default::default() },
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
        let c = calibration(&rows, "d", "personalized").unwrap();
        assert_eq!((c.trips, c.below, c.inside, c.above), (4, 0.25, 0.5, 0.25));
        assert!((c.width_pct - 16.0 / 150.0 * 100.0).abs() < 1e-9, "{c:?}");
        // The drives' s.d. is √44 (Σ (2k − 10)² / 10); the errors 0, −9, +20, +5 in it spread by their s.d.
        let z: Vec<f64> = [0.0, -9.0, 20.0, 5.0].iter().map(|e| e / 44f64.sqrt()).collect();
        let m = z.iter().sum::<f64>() / 4.0;
        let sd = (z.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 3.0).sqrt();
        assert!((c.z_sd - sd).abs() < 1e-9, "{c:?}");
        assert!(calibration(&rows, "d", "generic").is_none());
        assert!(report(&rows).contains("| d | personalized | 4 | 25 % | 50 % | 25 % | 10.7 % |"), "{}", report(&rows));
    }
}

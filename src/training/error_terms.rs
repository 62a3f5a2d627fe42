//! Where a profile's Wh/km error comes from: `evaluate`'s table of the
//! energy model's terms (the energy stage's attribution: drag, rolling,
//! grade, inertia, auxiliaries, regeneration) of each profile less its
//! reference's. Wh/km alone cannot tell a profile that is right from one
//! whose errors cancel (accelerating too hard and recovering it braking),
//! nor a short time on the road (standing) from a wrong speed.

use std::fmt::Write as _;

use super::evaluate::{mean, reference_of, ProfileMetrics, TripEval, TERMS};

/// The profiles whose energy error [`report`] takes apart: the
/// standing (`recorded_time` against the floored trace), the model's own
/// profile, the engine's estimate, the generic model's and the PID's.
const TERMS_OF: [&str; 5] = ["recorded_time", "overlap", "personalized", "generic", "pid"];

/// Per driver and profile: the mean over trips of each term's Wh/km less
/// its reference's ([`reference_of`]), regeneration's with the sign turned
/// (recovering less costs energy), so that a row's terms add up to its
/// Wh/km error in Wh/km.
pub fn term_errors(rows: &[TripEval], driver: &str, profile: &str) -> [f64; 6] {
    let rs: Vec<&TripEval> = rows.iter().filter(|r| r.driver == driver).collect();
    std::array::from_fn(|k| {
        let sign = if TERMS[k] == "regen" { -1.0 } else { 1.0 };
        mean(rs.iter().map(|r| {
            let m = &r.profiles[profile];
            sign * (m.terms_wh_per_km[k] - r.profiles[reference_of(m)].terms_wh_per_km[k])
        }))
    })
}

/// Per driver and profile: the mean over trips of its time on the road and
/// of its standing in it, s/km, less its reference's: per km, as the terms
/// are, so the auxiliaries' error follows the first.
pub fn time_errors(rows: &[TripEval], driver: &str, profile: &str) -> [f64; 2] {
    let rs: Vec<&TripEval> = rows.iter().filter(|r| r.driver == driver).collect();
    let per_km = |r: &TripEval, of: &dyn Fn(&ProfileMetrics) -> f64| {
        let m = &r.profiles[profile];
        (of(m) - of(&r.profiles[reference_of(m)])) / r.distance_km
    };
    [mean(rs.iter().map(|r| per_km(r, &|m| m.duration_s))), mean(rs.iter().map(|r| per_km(r, &|m| m.standing_s)))]
}

/// Where each profile's energy error comes from, term by term, and the
/// recorded trace's own terms for scale.
pub fn report(rows: &[TripEval]) -> String {
    let drivers: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.driver.as_str()).collect();
    let mut md = String::from(
        "\nWhere the Wh/km error comes from: each term of the energy model (the energy stage's attribution) \
         less the same term of the profile's reference (the trace `Wh/km vs true` compares it with: `recorded_time` for drawn stops, else `true`), \
         mean over the trips, Wh/km. `regen` is what regeneration recovers *less* than in the reference (recovering more is negative), \
         so a row's terms add up to its error in Wh/km. `aux` follows the time on the road, s/km against the reference's, \
         and of it the standing (the time beyond the profile's own speeds on the floored base: drawn stops' dwell, the recorded trace's waiting); \
         `inertia` the energy put into speeding up; `aero` the speed squared.\n\n",
    );
    let header = TERMS.iter().map(|t| if *t == "regen" { "regen (less recovered)" } else { t }).collect::<Vec<_>>().join(" | ");
    let _ = writeln!(md, "| driver | profile | time on the road s/km | standing s/km | Wh/km error | {header} |");
    let _ = writeln!(md, "|---|---|---|---|---|{}", "---|".repeat(TERMS.len()));
    for d in &drivers {
        for name in TERMS_OF {
            let e = term_errors(rows, d, name);
            let [time, standing] = time_errors(rows, d, name);
            let cells: Vec<String> = e.iter().map(|x| format!("{x:+.1}")).collect();
            let _ = writeln!(md, "| {d} | {name} | {time:+.1} | {standing:+.1} | {:+.1} | {} |", e.iter().sum::<f64>(), cells.join(" | "));
        }
    }
    let _ = writeln!(md, "\nThe recorded trace's own (`recorded_time`), mean over the trips: its time on the road and standing, s/km, and its terms, Wh/km:\n");
    let _ = writeln!(md, "| driver | time on the road s/km | standing s/km | Wh/km | {} |", TERMS.join(" | "));
    let _ = writeln!(md, "|---|---|---|---|{}", "---|".repeat(TERMS.len()));
    for d in &drivers {
        let rs: Vec<&TripEval> = rows.iter().filter(|r| r.driver == *d).collect();
        let of = |f: &dyn Fn(&ProfileMetrics) -> f64| mean(rs.iter().map(|r| f(&r.profiles["recorded_time"])));
        let per_km = |f: &dyn Fn(&ProfileMetrics) -> f64| mean(rs.iter().map(|r| f(&r.profiles["recorded_time"]) / r.distance_km));
        let cells: Vec<String> = (0..TERMS.len()).map(|k| format!("{:.1}", of(&|m| m.terms_wh_per_km[k]))).collect();
        let _ = writeln!(
            md,
            "| {d} | {:.0} | {:.0} | {:.1} | {} |",
            per_km(&|m| m.duration_s),
            per_km(&|m| m.standing_s),
            of(&|m| m.wh_per_km),
            cells.join(" | ")
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;

    /// A profile's terms less its reference's add up to its Wh/km error, and
    /// its time on the road and standing are per km as they are:
    /// a drawn-stops profile against the trace in its recorded time, the
    /// others against the floored one; recovering more is a negative entry.
    #[test]
    fn the_energy_error_is_taken_apart_term_by_term() {
        let m = |terms: [f64; 6], recorded_base: bool, (duration_s, standing_s): (f64, f64)| ProfileMetrics {
            wh_per_km: terms[..5].iter().sum::<f64>() - terms[5],
            terms_wh_per_km: terms,
            duration_s,
            standing_s,
            recorded_base,
            ..Default::default()
        };
        let (moving, waited) = ((150.0, 0.0), (200.0, 50.0));
        let mut profiles = BTreeMap::new();
        profiles.insert("true", m([10.0, 40.0, 5.0, 100.0, 30.0, 40.0], false, moving));
        profiles.insert("recorded_time", m([10.0, 40.0, 5.0, 102.0, 45.0, 41.0], false, waited));
        // Standing too short (aux −3: 30 s less of it on the 2 km), braking
        // harder (inertia +4, regen +2 recovered).
        profiles.insert("personalized", m([10.0, 40.0, 5.0, 106.0, 42.0, 43.0], true, (160.0, 20.0)));
        profiles.insert("pid", m([11.0, 40.0, 5.0, 150.0, 30.0, 80.0], false, moving));
        profiles.insert("overlap", m([10.0, 40.0, 5.0, 100.0, 30.0, 40.0], false, moving));
        profiles.insert("generic", m([10.0, 40.0, 5.0, 102.0, 45.0, 41.0], true, waited));
        let row = TripEval { driver: "d".into(), trip: "t".into(), distance_km: 2.0, log_period_s: 1.0, profiles, draws: 1, stops: None };
        let rows = [row];
        let of = |p: &str| term_errors(&rows, "d", p);
        assert_eq!(of("personalized"), [0.0, 0.0, 0.0, 4.0, -3.0, -2.0]);
        assert_eq!(of("pid"), [1.0, 0.0, 0.0, 50.0, 0.0, -40.0]);
        for p in ["personalized", "pid", "recorded_time"] {
            let r = &rows[0].profiles;
            let error = r[p].wh_per_km - r[reference_of(&r[p])].wh_per_km;
            assert!((of(p).iter().sum::<f64>() - error).abs() < 1e-9, "{p}");
        }
        let md = report(&rows);
        assert!(md.contains("| d | personalized | -20.0 | -15.0 | -1.0 | +0.0 | +0.0 | +0.0 | +4.0 | -3.0 | -2.0 |"), "{md}");
        assert!(md.contains("| d | recorded_time | +25.0 | +25.0 | +16.0 |"), "{md}");
        assert!(md.contains("| d | 100 | 25 | 161.0 |"), "{md}");
    }
}

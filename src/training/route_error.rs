//! `bev-batch route-error`: how far a driver's trips land from the model's
//! expected drive beyond what its drawn drives spread — the model's own
//! error on a route — measured on their validation trips and stored in the
//! model (`bev_batch.route_error`), for the uncertainty stage to draw.
//!
//! Why: the drives vary which lights are red, how each stop brakes and
//! pulls away, and how long it stands. A recorded trip also lands off the
//! drives' mean by what the model gets wrong on that route: which signals
//! it expects red, its speed between them. On the shipped models the band
//! from the drives alone held 56–68 % of the whole test trips in its
//! P10–P90, not 80 %, and the trips spread about the drives' mean 1.3–2.0×
//! as widely as the drives. Measured on trips the weights never fit (early
//! stopping picks among epochs, not routes), the spread is what the model
//! will get wrong on a route it has not seen — a little optimistic, as the
//! dip rate (`signal_rate`) and the rollout are chosen on those trips too.

use super::evaluate::{reference_of, TripEval};
use crate::driver::contract::RouteError;
use crate::stages::uncertainty::mean_sd;

/// The fewest trips a route error is measured from by default
/// (`route-error --min-trips`): the spread of fewer says little (its own
/// relative error is about 1/√(2n)).
pub const MIN_TRIPS: usize = 5;

/// The route error of `profile` (the engine's estimate, `personalized`)
/// over `rows`: σ² = mean(e²) − mean(s²), e a trip's (recorded − the
/// drives' mean) / that mean and s the drives' s.d. / their mean, so that
/// a drive's spread with a factor of s.d. σ drawn into it spreads as the
/// trips do. About 0, not about the mean error: a route set's bias is as
/// much what the model does not know as the scatter. 0 when the drives
/// already spread as widely; at most [`RouteError::MAX_REL_SD`]. It holds
/// at the trips' harmonic mean length (`RouteError::km`, where the mean of
/// a variance ∝ 1/length is), and on other routes as
/// [`RouteError::rel_sd_at`] scales it.
/// `vehicle` is the one the energy was taken on; `min_trips` the fewest
/// trips to measure from ([`MIN_TRIPS`]).
///
/// With a `prior` (the route error of the model a fine-tuned one started
/// from, `bev_batch.route_error_prior`), fewer trips are not refused but
/// padded: σ² = (n·σ̂² + (min_trips − n)·σ₀²) / min_trips, σ₀ the prior's at
/// these trips' length (by `RouteError::rel_sd_at`'s law without its cap
/// on shorter routes: the result is scaled from that length again) — the prior as worth the trips that are missing, so
/// that one odd trip neither sets the band nor is ignored, and the driver's
/// own trips take over as they come (from `min_trips` on, theirs alone).
pub fn fit(rows: &[TripEval], profile: &str, vehicle: &str, min_trips: usize, prior: Option<&RouteError>) -> Result<RouteError, String> {
    let (mut e2, mut s2, mut per_km) = (Vec::new(), Vec::new(), 0.0);
    let mut drivers = std::collections::BTreeSet::new();
    for r in rows {
        let Some(m) = r.profiles.get(profile) else { continue };
        if m.drives_wh_per_km.len() < 2 {
            continue;
        }
        let (mean, sd) = mean_sd(&m.drives_wh_per_km);
        let truth = r.profiles.get(reference_of(m)).map(|t| t.wh_per_km);
        match truth {
            Some(t) if mean > 0.0 && t.is_finite() && sd.is_finite() && r.distance_km > 0.0 => {
                e2.push(((t - mean) / mean).powi(2));
                s2.push((sd / mean).powi(2));
                per_km += 1.0 / r.distance_km;
                drivers.insert(r.driver.clone());
            }
            _ => {}
        }
    }
    let n = e2.len();
    if n == 0 || (n < min_trips && prior.is_none()) {
        return Err(format!(
            "{n} trips with drawn drives of profile `{profile}`: a route error is measured from at least {min_trips}{}",
            if n == 0 {
                ""
            } else {
                " (or fewer padded with a prior's: `--prior MODEL`, or the one a model fine-tuned with `train --init` holds)"
            }
        ));
    }
    let avg = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
    let own = (avg(&e2) - avg(&s2)).max(0.0);
    let km = n as f64 / per_km;
    let (var, prior_trips) = match prior {
        Some(p) if n < min_trips => {
            let k = min_trips - n;
            ((n as f64 * own + k as f64 * p.var_at(km, f64::INFINITY)) / min_trips as f64, k)
        }
        _ => (own, 0),
    };
    Ok(RouteError {
        trips: n,
        drivers: drivers.into_iter().collect(),
        vehicle: vehicle.to_string(),
        wh_per_km_rel_sd: var.sqrt().min(RouteError::MAX_REL_SD),
        km,
        prior_trips,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::training::bands::tests::trip;

    /// Drives at 190 and 210 (mean 200, s.d. √200 = 7.07 %); the trips
    /// land 10 % above and below: σ² = 0.01 − 0.005.
    #[test]
    fn the_route_error_is_the_trips_spread_beyond_the_drives() {
        let rows: Vec<TripEval> = (0..6).map(|k| trip(k, if k % 2 == 0 { 220.0 } else { 180.0 }, vec![190.0, 210.0])).collect();
        let r = fit(&rows, "personalized", "leaf", MIN_TRIPS, None).unwrap();
        assert_eq!((r.trips, r.km, r.drivers.clone(), r.vehicle.as_str()), (6, 1.0, vec!["d".to_string()], "leaf"));
        assert!(fit(&rows[..4], "personalized", "leaf", 4, None).is_ok(), "--min-trips 4");
        assert!((r.wh_per_km_rel_sd - 0.005f64.sqrt()).abs() < 1e-12, "{r:?}");
        // A bias counts as much as a scatter: every trip 10 % above.
        let biased: Vec<TripEval> = (0..6).map(|k| trip(k, 220.0, vec![190.0, 210.0])).collect();
        assert!((fit(&biased, "personalized", "leaf", MIN_TRIPS, None).unwrap().wh_per_km_rel_sd - r.wh_per_km_rel_sd).abs() < 1e-12);
        // Trips inside the drives' own spread: no route error.
        let close: Vec<TripEval> = (0..6).map(|k| trip(k, 201.0, vec![190.0, 210.0])).collect();
        assert_eq!(fit(&close, "personalized", "leaf", MIN_TRIPS, None).unwrap().wh_per_km_rel_sd, 0.0);
        // Too few trips, or no drawn drives: refused, saying why.
        let e = fit(&rows[..4], "personalized", "leaf", MIN_TRIPS, None).unwrap_err();
        assert!(e.contains("4 trips") && e.contains("at least 5"), "{e}");
        assert!(fit(&rows, "generic", "leaf", MIN_TRIPS, None).unwrap_err().contains("0 trips"));
        // The length it holds at: 1 and 3 km trips' harmonic mean, 1.5 km.
        let mut mixed = rows.clone();
        for r in mixed.iter_mut().step_by(2) {
            r.distance_km = 3.0;
        }
        assert!((fit(&mixed, "personalized", "leaf", MIN_TRIPS, None).unwrap().km - 1.5).abs() < 1e-12);
        // A far-off model is capped where a band says nothing.
        let far: Vec<TripEval> = (0..6).map(|k| trip(k, 2000.0, vec![190.0, 210.0])).collect();
        assert_eq!(fit(&far, "personalized", "leaf", MIN_TRIPS, None).unwrap().wh_per_km_rel_sd, RouteError::MAX_REL_SD);
    }

    /// A fine-tuned model's prior pads too few trips up to `min_trips`, at
    /// their length, and leaves enough trips alone.
    #[test]
    fn too_few_trips_are_padded_with_the_prior() {
        let rows: Vec<TripEval> = (0..6).map(|k| trip(k, if k % 2 == 0 { 220.0 } else { 180.0 }, vec![190.0, 210.0])).collect();
        let prior =
            RouteError { trips: 90, drivers: vec!["g".into()], vehicle: "leaf".into(), wh_per_km_rel_sd: 0.12, km: 2.0, prior_trips: 0 };
        let two = fit(&rows[..2], "personalized", "leaf", MIN_TRIPS, Some(&prior)).unwrap();
        let want = (2.0 * 0.005 + 3.0 * prior.rel_sd_at(1.0).powi(2)) / 5.0;
        assert!((two.wh_per_km_rel_sd - want.sqrt()).abs() < 1e-12, "{two:?}");
        assert!(prior.rel_sd_at(1.0) > 0.12, "taken at the trips' 1 km, not the prior's 2 km");
        assert_eq!((two.trips, two.prior_trips, two.km), (2, 3, 1.0));
        let enough = fit(&rows, "personalized", "leaf", MIN_TRIPS, Some(&prior)).unwrap();
        assert_eq!(enough, fit(&rows, "personalized", "leaf", MIN_TRIPS, None).unwrap(), "from min_trips on, the trips' alone");
        // No trip at all: nothing to pad (the model draws its prior as it is).
        let e = fit(&rows[..2], "generic", "leaf", MIN_TRIPS, Some(&prior)).unwrap_err();
        assert!(e.contains("0 trips") && !e.contains("padded"), "{e}");
        let e = fit(&rows[..2], "personalized", "leaf", MIN_TRIPS, None).unwrap_err();
        assert!(e.contains("2 trips") && e.contains("padded with a prior's") && e.contains("--prior MODEL"), "{e}");
        // Trips far shorter than the prior's: its share at their length is
        // not capped, so that scaled to a long route it is the prior's there.
        let mut short = rows[..1].to_vec();
        short[0].distance_km = 0.1;
        let one = fit(&short, "personalized", "leaf", MIN_TRIPS, Some(&prior)).unwrap();
        assert!(one.wh_per_km_rel_sd > prior.rel_sd_at(0.1), "{one:?}");
        let (padded, of_prior) = (one.var_at(10.0, RouteError::SHORTER_MAX), prior.var_at(10.0, RouteError::SHORTER_MAX));
        assert!(padded >= 0.8 * of_prior, "at 10 km: {padded} against the prior's {of_prior}");
    }
}

//! Which rollout a model runs with, chosen on its drivers' validation trips.
//!
//! The paper feeds each window the PID's past states (as in training); its
//! "sequences generated autoregressively" feed it the model's own earlier
//! prediction. Which one predicts a driver better depends on the model, so
//! `train` (and `bev-batch stops`, for a model already written) runs both on
//! the validation trips and stores the one with the lower speed error as
//! `bev_batch.rollout`, for the driver stage's `rollout: auto`. Measured with
//! the driver stage's default settings otherwise (`seams: overlap`) and the
//! model's own signals (`stops: model`), on the metres a model predicts
//! (from s_P on).

use super::dataset::Trip;
use crate::driver::batch::{Rollout, RolloutChoice};
use crate::driver::model::DriverModel;
use crate::stages::driver::{run_batched, DriverParams, StopsMode, PREDICTED};

/// Speed MAE of `model` run with `rollout` over `trips`, km/h, pooled over
/// their predicted metres (NaN when there is none).
fn mae_kph(model: &DriverModel, trips: &[&Trip], rollout: Rollout) -> Result<f64, String> {
    // The model's own signals: a drawn stop is the same in both rollouts
    // and would only add the draw's error to both.
    let p = DriverParams { rollout, stops: StopsMode::Model, ..DriverParams::default() };
    let items: Vec<_> = trips.iter().map(|t| &t.item).collect();
    let (out, _) = run_batched(&p, model, &items);
    let (mut sum, mut n) = (0.0, 0usize);
    // A trip the driver stage fails on is left out (as the engine leaves out
    // a failed route), not the whole choice.
    for (t, r) in trips.iter().zip(&out) {
        let Some(v) = r.as_ref().ok().and_then(|item| item.f64s(PREDICTED, "speed_mps").ok()) else {
            tracing::warn!("trip {}: the driver stage failed on it; left out of the rollout choice", t.trip);
            continue;
        };
        for (a, b) in v.iter().zip(&t.v_true_mps).skip(model.contract.past_m) {
            sum += (a - b).abs() * 3.6;
            n += 1;
        }
    }
    Ok(if n == 0 { f64::NAN } else { sum / n as f64 })
}

/// The rollout `model` predicts `trips` (validation trips) better with;
/// `None` when they have no metre to predict.
pub fn choose(model: &DriverModel, trips: &[&Trip]) -> Result<Option<RolloutChoice>, String> {
    let pid = mae_kph(model, trips, Rollout::Pid)?;
    let ar = mae_kph(model, trips, Rollout::Autoregressive)?;
    if !(pid.is_finite() && ar.is_finite()) {
        return Ok(None);
    }
    Ok(Some(RolloutChoice::by_error(pid, ar, trips.len())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lower_error_wins_and_a_tie_keeps_the_papers() {
        assert_eq!(RolloutChoice::by_error(2.5, 2.4, 3).chosen, Rollout::Autoregressive);
        assert_eq!(RolloutChoice::by_error(2.4, 2.5, 3).chosen, Rollout::Pid);
        assert_eq!(RolloutChoice::by_error(2.4, 2.4, 3).chosen, Rollout::Pid);
        assert!(RolloutChoice::by_error(2.4, 2.4, 3).check().is_empty());
    }
}

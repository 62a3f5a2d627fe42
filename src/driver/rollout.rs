//! Where a window's past vehicle states come from (the rollout), and the
//! choice a model stores of it (`bev_batch.rollout`, made on its drivers'
//! validation trips by `training::rollout`).

/// Where a window's past vehicle states (speed, acceleration) come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rollout {
    /// The PID profile's, as in training (the paper's inference): every
    /// window starts again from the PID's states, so consecutive windows
    /// need not join (the 10 m sawtooth before the filter).
    #[default]
    Pid,
    /// The model's own prediction for the metres it has already predicted
    /// (the paper's "sequences generated autoregressively"): windows run in
    /// waves, the k-th window of every route in one call, each seeing what
    /// the previous windows predicted. The first s_P metres stay the PID's.
    Autoregressive,
    /// The one the model's `bev_batch.rollout` names: chosen by `train` (or
    /// `bev-batch stops`) as the one with the lower speed error on the
    /// driver's validation trips. `pid` for a model without it.
    Auto,
}

impl Rollout {
    /// Its name in a pipeline and in `bev_batch.rollout`.
    pub fn name(self) -> &'static str {
        match self {
            Rollout::Pid => "pid",
            Rollout::Autoregressive => "autoregressive",
            Rollout::Auto => "auto",
        }
    }

    /// `Auto` resolved with a model's stored `choice`; the others as they are.
    pub fn resolve(self, choice: Option<&RolloutChoice>) -> Rollout {
        match self {
            Rollout::Auto => choice.map_or(Rollout::Pid, |r| r.chosen),
            r => r,
        }
    }
}

/// `bev_batch.rollout`: the rollout a model runs best with, and the evidence.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutChoice {
    /// `pid` or `autoregressive` (never `auto`).
    pub chosen: Rollout,
    /// Speed MAE on the validation trips from metre s_P on, km/h, with each.
    pub mae_pid_kph: f64,
    pub mae_autoregressive_kph: f64,
    /// Validation trips it was measured on.
    pub trips: usize,
}

impl RolloutChoice {
    /// The choice by the lower of the two errors (a tie keeps the paper's `pid`).
    pub fn by_error(mae_pid_kph: f64, mae_autoregressive_kph: f64, trips: usize) -> RolloutChoice {
        let chosen = if mae_autoregressive_kph < mae_pid_kph { Rollout::Autoregressive } else { Rollout::Pid };
        RolloutChoice { chosen, mae_pid_kph, mae_autoregressive_kph, trips }
    }

    /// What is wrong with a stored choice.
    pub fn check(&self) -> Vec<String> {
        let mut e = Vec::new();
        if self.chosen == Rollout::Auto {
            e.push("`chosen` must be `pid` or `autoregressive`, not `auto`".to_string());
        }
        for (k, v) in [("mae_pid_kph", self.mae_pid_kph), ("mae_autoregressive_kph", self.mae_autoregressive_kph)] {
            if !(v.is_finite() && v >= 0.0) {
                e.push(format!("`{k}` must be a finite error ≥ 0, found {v}"));
            }
        }
        e
    }
}

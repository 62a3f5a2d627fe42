//! The columnar data of one work item as it flows through the stages.
//!
//! An item holds named frames (polars `DataFrame`s): a source writes e.g. the
//! `cycle` frame (`time_s, speed_mps, grade`), stages read and extend frames
//! column by column. Energy results per speed profile are kept beside the
//! frames as summaries for the aggregates table.

use std::collections::BTreeMap;
use std::fmt;

use indexmap::IndexMap;
use polars::prelude::*;

/// The frame the route processor writes: one row per metre of the matched
/// path (its columns: `features::GRID_COLUMNS`).
pub const GRID: &str = "grid";

/// Column data types the engine checks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum DType {
    F64,
    Bool,
    I64,
    Str,
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DType::F64 => "f64",
            DType::Bool => "bool",
            DType::I64 => "i64",
            DType::Str => "str",
        })
    }
}

/// A declared column: `frame.name` of a type and unit.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ColumnSpec {
    pub frame: String,
    pub name: &'static str,
    pub dtype: DType,
    pub unit: &'static str,
}

impl ColumnSpec {
    pub fn new(frame: &str, name: &'static str, dtype: DType, unit: &'static str) -> Self {
        ColumnSpec { frame: frame.to_string(), name, dtype, unit }
    }
    pub fn f64(frame: &str, name: &'static str, unit: &'static str) -> Self {
        Self::new(frame, name, DType::F64, unit)
    }
    /// `frame.name`
    pub fn key(&self) -> String {
        format!("{}.{}", self.frame, self.name)
    }
}

impl fmt::Display for ColumnSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "`{}` ({}, {})", self.key(), self.dtype, self.unit)
    }
}

/// Errors reading or extending a frame.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("frame `{0}` is missing")]
    MissingFrame(String),
    #[error("column `{frame}.{column}` is missing")]
    MissingColumn { frame: String, column: String },
    #[error("column `{frame}.{column}`: {message}")]
    BadColumn { frame: String, column: String, message: String },
    #[error("frame `{frame}`: {source}")]
    Polars { frame: String, source: PolarsError },
}

/// Everything one work item carries between stages.
#[derive(Default, Clone)]
pub struct ItemData {
    pub frames: IndexMap<String, DataFrame>,
    /// Energy summary per speed profile (profile name → summary).
    pub summaries: IndexMap<String, EnergySummary>,
}

impl ItemData {
    pub fn frame(&self, name: &str) -> Result<&DataFrame, FrameError> {
        self.frames.get(name).ok_or_else(|| FrameError::MissingFrame(name.to_string()))
    }

    /// A column's values through `cast` (the typed view, or why not), with
    /// nulls an error rather than silently zeros.
    fn values<T>(
        &self,
        frame: &str,
        column: &str,
        cast: impl FnOnce(&Column) -> Result<(usize, Vec<T>), String>,
    ) -> Result<Vec<T>, FrameError> {
        let df = self.frame(frame)?;
        let col = df.column(column).map_err(|_| FrameError::MissingColumn { frame: frame.to_string(), column: column.to_string() })?;
        let bad = |message: String| FrameError::BadColumn { frame: frame.to_string(), column: column.to_string(), message };
        match cast(col) {
            Err(m) => Err(bad(m)),
            Ok((nulls, _)) if nulls > 0 => Err(bad(format!("{nulls} null values"))),
            Ok((_, v)) => Ok(v),
        }
    }

    /// A float column as a contiguous vector (nulls are an error, not zeros).
    pub fn f64s(&self, frame: &str, column: &str) -> Result<Vec<f64>, FrameError> {
        self.values(frame, column, |c| {
            let ca = c.f64().map_err(|_| format!("expected f64, found {}", c.dtype()))?;
            Ok((ca.null_count(), ca.into_no_null_iter().collect()))
        })
    }

    /// An integer column (nulls are an error).
    pub fn i64s(&self, frame: &str, column: &str) -> Result<Vec<i64>, FrameError> {
        self.values(frame, column, |c| {
            let ca = c.i64().map_err(|_| format!("expected i64, found {}", c.dtype()))?;
            Ok((ca.null_count(), ca.into_no_null_iter().collect()))
        })
    }

    /// A string column (nulls are an error).
    pub fn strs(&self, frame: &str, column: &str) -> Result<Vec<String>, FrameError> {
        self.values(frame, column, |c| {
            let ca = c.str().map_err(|_| format!("expected str, found {}", c.dtype()))?;
            Ok((ca.null_count(), ca.iter().map(|s| s.unwrap_or("").to_string()).collect()))
        })
    }

    /// A boolean column (nulls are an error).
    pub fn bools(&self, frame: &str, column: &str) -> Result<Vec<bool>, FrameError> {
        self.values(frame, column, |c| {
            let ca = c.bool().map_err(|_| format!("expected bool, found {}", c.dtype()))?;
            Ok((ca.null_count(), ca.iter().map(|b| b.unwrap_or(false)).collect()))
        })
    }

    /// Add (or replace) columns of a frame; all must have the frame's height.
    pub fn set_columns(&mut self, frame: &str, columns: Vec<Column>) -> Result<(), FrameError> {
        let df = self.frames.get_mut(frame).ok_or_else(|| FrameError::MissingFrame(frame.to_string()))?;
        for c in columns {
            df.with_column(c).map_err(|source| FrameError::Polars { frame: frame.to_string(), source })?;
        }
        Ok(())
    }
}

/// A route's ambient conditions, one row: `temperature_c` (°C), present
/// when the route has a temperature (a source's or the `weather:` table's).
pub const AMBIENT: &str = "ambient";

/// The driver stage's model ensemble (`ensemble: true`), long format, one
/// row per member and metre: `member` (0 is the driver's `model:`, 1… its
/// `ensemble:` models in order), `distance_m` (m), `speed_mps` (m/s, each
/// member's filtered per-metre profile, as `predicted.speed_mps`).
pub const ENSEMBLE: &str = "ensemble";

/// The uncertainty stage's SOC band: one row per stretch, `distance_m` (m,
/// its end) and `soc_p10, soc_p50, soc_p90` (0–1) over the draws.
pub const SOC_BAND: &str = "soc_band";

/// Per-profile totals that become one row of `aggregates.parquet`.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct EnergySummary {
    pub distance_km: f64,
    pub duration_s: f64,
    pub energy_wh: f64,
    /// `None` for a zero-distance profile.
    pub wh_per_km: Option<f64>,
    pub aero_wh: f64,
    pub rolling_wh: f64,
    pub grade_wh: f64,
    pub inertia_wh: f64,
    pub aux_wh: f64,
    pub regen_wh: f64,
    pub soc_start: f64,
    pub soc_end: f64,
    pub soc_min: f64,
    /// SOC reached the lower bound somewhere.
    pub soc_hit_min: bool,
    /// SOC reached the upper bound somewhere.
    pub soc_hit_max: bool,
    /// Set by an `eco` stage on the profile it judges: Wh/km above its
    /// reference profile's, that as % of the reference's, and the segment
    /// of largest excess (`stages::eco`). `None` otherwise.
    pub eco_delta_wh_per_km: Option<f64>,
    pub eco_delta_pct: Option<f64>,
    pub eco_top_from_m: Option<f64>,
    pub eco_top_to_m: Option<f64>,
    pub eco_top_delta_wh: Option<f64>,
    /// Results of the insight stages (climate, attribution, uncertainty),
    /// each an aggregates column that is null where no stage set it.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub insights: BTreeMap<Insight, f64>,
}

macro_rules! insights {
    ($($variant:ident = $column:literal, $unit:literal, $doc:literal;)*) => {
        /// An optional per-profile result, one column of `aggregates.parquet`
        /// (`docs/outputs.md` lists them with their definitions).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
        pub enum Insight {
            $(#[doc = $doc] #[serde(rename = $column)] $variant),*
        }

        impl Insight {
            /// Every insight, in the order of their aggregates columns.
            pub const ALL: &'static [Insight] = &[$(Insight::$variant),*];

            pub fn column(self) -> &'static str {
                match self { $(Insight::$variant => $column),* }
            }

            pub fn unit(self) -> &'static str {
                match self { $(Insight::$variant => $unit),* }
            }
        }
    };
}

insights! {
    TemperatureC = "temperature_c", "°C", "Ambient temperature the profile was evaluated at (energy stage).";
    HvacW = "hvac_w", "W", "Cabin heating/cooling power added to the auxiliaries at that temperature.";
    DriverBeyondTrainingShare = "driver_beyond_training_share", "1", "Share of a driver profile's metres beyond its model's training data (driver stage, `beyond_training:`).";
    CauseStopSignalWh = "cause_stop_signal_wh", "Wh", "Energy due to stopping at traffic signals (attribution stage).";
    CauseStopSignWh = "cause_stop_sign_wh", "Wh", "Energy due to stopping at stop signs.";
    CauseYieldWh = "cause_yield_wh", "Wh", "Energy due to stopping at yield signs.";
    CauseJunctionWh = "cause_junction_wh", "Wh", "Energy due to stopping at sharp turns at junctions.";
    CauseCurveWh = "cause_curve_wh", "Wh", "Energy due to slowing for curves.";
    CauseSpeedingWh = "cause_speeding_wh", "Wh", "Energy due to driving above the posted limit.";
    CauseStyleWh = "cause_style_wh", "Wh", "Energy of the driver's style against the reference (PID) driver on the same rules.";
    CauseGradeWh = "cause_grade_wh", "Wh", "Net energy due to the route's grade.";
    CauseAuxStandingWh = "cause_aux_standing_wh", "Wh", "Auxiliary energy while standing.";
    CauseBaseWh = "cause_base_wh", "Wh", "What is left: cruising at the limits on a flat road with no stops.";
    GradeRecoveredWh = "grade_recovered_wh", "Wh", "Of the energy spent climbing, what the descents gave back (not a part: net grade = climbing − recovered).";
    SignalsN = "signals_n", "1", "Traffic signals on the route.";
    StopsN = "stops_n", "1", "Stops (speed below 0.5 m/s) in the profile.";
    WhPerKmP10 = "wh_per_km_p10", "Wh/km", "10th percentile of Wh/km over the uncertainty stage's draws.";
    WhPerKmP50 = "wh_per_km_p50", "Wh/km", "Median Wh/km over the draws.";
    WhPerKmP90 = "wh_per_km_p90", "Wh/km", "90th percentile of Wh/km over the draws.";
    WhPerKmMean = "wh_per_km_mean", "Wh/km", "Mean Wh/km over the draws: the route's expected consumption.";
    SocEndP10 = "soc_end_p10", "1", "10th percentile of the SOC at arrival over the draws.";
    SocEndP50 = "soc_end_p50", "1", "Median SOC at arrival over the draws.";
    SocEndP90 = "soc_end_p90", "1", "90th percentile of the SOC at arrival over the draws.";
    SocEndMean = "soc_end_mean", "1", "Mean SOC at arrival over the draws.";
    SignalStopShare = "signal_stop_share", "1", "The share of the route's signals the draws stop at on average (the driver's learned share, or the stage's; with the model's dip rate, as often as its slowdown on this route says).";
    ModelMembersN = "model_members_n", "1", "Driver models the draws were spread over (the model and its ensemble; 1 without one).";
    RouteErrorRelSd = "route_error_rel_sd", "1", "The driver model's route error drawn into the band (relative s.d. of Wh/km, its `bev_batch.route_error`, learned on its driver's validation trips, else the `bev_batch.route_error_prior` of the model it was fine-tuned from; 0: none drawn).";
    RouteErrorPrior = "route_error_prior", "1", "1 when the route error drawn is the prior of a fine-tuned model not measured yet (the `bev_batch.route_error_prior` of the model it was fine-tuned from, `bev-batch route-error` measures its own), else 0.";
    WhPerKmModelSd = "wh_per_km_model_sd", "Wh/km", "Standard deviation of Wh/km over the ensemble's members alone (no stops drawn): the model's own uncertainty.";
}

//! `trajectories/<route>+<driver>+<vehicle>.parquet`: every speed profile of one
//! item with energy results, one row per sample (per second for drive cycles,
//! per metre for routes), stacked with a `profile` column.
//!
//! Columns: `route_id, driver_id, vehicle_id, profile` (str), then the profile
//! frame's columns in a fixed order: `time_s, distance_m, speed_mps,
//! speed_mean_mps, accel_mps2, grade, f_inertia_n, f_grade_n, f_aero_n,
//! f_rolling_n, p_wheel_w, p_motor_w, p_batt_w, energy_wh, soc, soc_clamped`.
//! Power and force values on row *i* belong to the interval ending at row *i*.

use std::path::{Path, PathBuf};

use polars::prelude::*;

use crate::frames::ItemData;

pub const COLUMNS: &[&str] = &[
    "time_s",
    "distance_m",
    "speed_mps",
    "speed_mean_mps",
    "accel_mps2",
    "grade",
    "f_inertia_n",
    "f_grade_n",
    "f_aero_n",
    "f_rolling_n",
    "p_wheel_w",
    "p_motor_w",
    "p_batt_w",
    "energy_wh",
    "soc",
    "soc_clamped",
];

pub fn file_name(route: &str, driver: &str, vehicle: &str) -> String {
    format!("{route}+{driver}+{vehicle}.parquet")
}

pub fn path(dir: &Path, route: &str, driver: &str, vehicle: &str) -> PathBuf {
    dir.join("trajectories").join(file_name(route, driver, vehicle))
}

/// `bands/<route>+<driver>+<vehicle>.parquet`: the uncertainty stage's SOC
/// band of an item (`distance_m, soc_p10, soc_p50, soc_p90`, one row per
/// stretch), which the recording logs beside the profiles.
pub fn band_path(dir: &Path, route: &str, driver: &str, vehicle: &str) -> PathBuf {
    dir.join("bands").join(file_name(route, driver, vehicle))
}

/// Stack the profiles that have energy results into one table.
pub fn to_frame(item: &ItemData, route: &str, driver: &str, vehicle: &str) -> PolarsResult<Option<DataFrame>> {
    let mut out: Option<DataFrame> = None;
    for profile in item.summaries.keys() {
        let Some(df) = item.frames.get(profile) else { continue };
        let n = df.height();
        let mut cols = vec![
            Column::new("route_id".into(), vec![route; n]),
            Column::new("driver_id".into(), vec![driver; n]),
            Column::new("vehicle_id".into(), vec![vehicle; n]),
            Column::new("profile".into(), vec![profile.as_str(); n]),
        ];
        for name in COLUMNS {
            cols.push(df.column(name)?.clone());
        }
        let part = DataFrame::new(n, cols)?;
        out = Some(match out {
            None => part,
            Some(mut acc) => {
                acc.vstack_mut_owned(part)?;
                acc
            }
        });
    }
    Ok(out)
}

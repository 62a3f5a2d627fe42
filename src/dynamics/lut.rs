//! Required-distance look-up table for the command-velocity generator.
//!
//! `required(v0, a0, v_t)` is the shortest distance D such that, starting at
//! speed v0 with acceleration a0 (and zero jerk) and following the curve law
//! `v_c = v0 − |(v0 − v_aim)·tanh(k·D/(s_f − s))|` toward a point D ahead,
//! the vehicle is at or below v_t when it reaches that point (for v_t = 0: has
//! halted at or before it). `v_aim` is v_t less a small margin, because a
//! tracker converging from above never quite reaches its command.
//!
//! Entries are found by bisection on simulations of the real controller
//! (`controller::step` with the run's parameters) over a grid of v0 (0.5 m/s),
//! v_t (1 m/s) and a0 ∈ {0, a_max/2, a_max}; `a_max` rows are the worst case
//! of the paper (initial acceleration 2 m/s²) and give the look-ahead horizon.
//! Built once per parameter set and shared by all workers.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use rayon::prelude::*;
use sha2::Digest;

use super::controller::{step, State};
use super::PidParams;

pub const V_STEP: f64 = 0.5;
pub const VT_STEP: f64 = 1.0;
pub const V_MAX: f64 = 45.0;
/// How far below the target speed the law aims, m/s. For a stop the aim is
/// below zero, so the command pushes through zero and the vehicle halts
/// decisively instead of creeping toward the line.
pub const AIM_MARGIN_MPS: f64 = 0.4;

/// The speed the curve law converges to for target `v_t`. (Stop tracking
/// latches its command at this value once the law falls below the margin:
/// otherwise the vehicle would creep asymptotically toward the law's zero.)
pub fn aim(v_f: f64, v_t: f64) -> f64 {
    // Proportional part: a tracker lags its command by a fraction of the
    // speed change, so a fixed margin would make small slowdowns need the
    // longest distances.
    v_t - AIM_MARGIN_MPS.max(0.15 * (v_f - v_t))
}

/// Bump when the law, the grid or the solver change: stored tables are
/// then rebuilt instead of read.
pub const TABLE_VERSION: &str = "required-distance-v1";
const MAGIC: &[u8] = b"BEVBATCH-LUT\n";

#[derive(Debug, PartialEq)]
pub struct RequiredDistance {
    nv: usize,
    nt: usize,
    /// [a index][v0 index][v_t index] → metres
    table: Vec<f64>,
    a_levels: [f64; 3],
}

/// Speed when reaching `d` metres ahead (0 if halted before), following the law.
pub fn arrive_speed(p: &PidParams, v0: f64, a0: f64, v_t: f64, d: f64) -> f64 {
    let v_aim = aim(v0, v_t);
    let mut x = State { v: v0, a: a0, ..Default::default() };
    let max_steps = (600.0 / p.h_s) as usize;
    let mut latched = false;
    for _ in 0..max_steps {
        let rem = d - x.s;
        if rem <= 0.0 {
            return x.v;
        }
        let vc = if latched { v_aim } else { law(p, v0, v_aim, d, rem) };
        // Stop tracking: once the law reaches zero the command stays there until the halt.
        latched |= v_t <= 0.0 && vc <= AIM_MARGIN_MPS;
        x = step(p, &x, vc);
        if x.v <= 0.0 && x.s <= d {
            return 0.0;
        }
        if v_t > 0.0 && x.v <= v_t && x.a >= -1e-9 && x.s < d {
            // Settled at or below the target before the point: it stays there.
            return x.v;
        }
    }
    x.v
}

/// The curve law `v_c = v_f − |(v_f − v_aim)·tanh(k·s_r/(s_f − s))|`.
#[inline]
pub fn law(p: &PidParams, v_f: f64, v_aim: f64, s_r: f64, rem: f64) -> f64 {
    if rem <= 0.0 {
        v_aim
    } else {
        v_f - ((v_f - v_aim) * (p.k_curve * s_r / rem).tanh()).abs()
    }
}

fn solve(p: &PidParams, v0: f64, a0: f64, v_t: f64) -> f64 {
    if v0 <= v_t {
        return 0.0;
    }
    let ok = |d: f64| {
        let v = arrive_speed(p, v0, a0, v_t, d);
        if v_t <= 0.0 {
            v <= 0.0
        } else {
            v <= v_t
        }
    };
    let mut hi = 10.0 + v0 * v0 / (2.0 * 0.5);
    while !ok(hi) && hi < 1e5 {
        hi *= 2.0;
    }
    let mut lo = 0.0;
    for _ in 0..16 {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// The tables of a run, by [`RequiredDistance::key`]: built once before
/// any route runs (`resources::Resources`) and only read by the PID stage.
pub type Tables = HashMap<String, Arc<RequiredDistance>>;

impl RequiredDistance {
    /// The table for `p`, read from `<dir>/lut/<key>.bin` when one is stored
    /// there intact, else built and stored. Building takes seconds
    /// (bisection over simulations of the controller); a fleet of short runs
    /// or shards should not pay it each time. A table that cannot be stored
    /// is still returned (with a warning).
    pub fn stored(p: &PidParams, dir: &Path) -> RequiredDistance {
        let key = Self::key(p);
        let path = dir.join("lut").join(format!("{key}.bin"));
        if let Ok(bytes) = std::fs::read(&path) {
            match Self::from_bytes(&bytes, &key) {
                Ok(t) => return t,
                Err(e) => tracing::warn!("stored table {} rejected ({e}); rebuilding it", path.display()),
            }
        }
        let t = Self::build(p);
        let bytes = t.to_bytes(&key);
        let written = crate::files::write_atomic(&path, |f| {
            use std::io::Write;
            f.write_all(&bytes).map_err(|source| crate::output::OutputError::Io { path: path.clone(), source })
        });
        if let Err(e) = written {
            tracing::warn!("could not store the required-distance table: {e}");
        }
        t
    }

    pub fn build(p: &PidParams) -> RequiredDistance {
        let nv = (V_MAX / V_STEP) as usize + 1;
        let nt = (V_MAX / VT_STEP) as usize + 1;
        let a_levels = [0.0, 0.5 * p.a_max_mps2, p.a_max_mps2];
        let cells: Vec<(usize, usize, usize)> =
            (0..3).flat_map(|ai| (0..nv).flat_map(move |vi| (0..nt).map(move |ti| (ai, vi, ti)))).collect();
        let table: Vec<f64> =
            cells.par_iter().map(|&(ai, vi, ti)| solve(p, vi as f64 * V_STEP, a_levels[ai], ti as f64 * VT_STEP)).collect();
        RequiredDistance { nv, nt, table, a_levels }
    }

    fn at(&self, ai: usize, vi: usize, ti: usize) -> f64 {
        self.table[(ai * self.nv + vi) * self.nt + ti]
    }

    /// Required distance from (v0, a0) to be at or below v_t at the point.
    /// Interpolated linearly in v0 and a0; v_t is rounded down to the grid
    /// (a lower target needs more distance: the conservative side).
    pub fn required(&self, v0: f64, a0: f64, v_t: f64) -> f64 {
        let v0 = v0.clamp(0.0, V_MAX);
        if v0 <= v_t {
            return 0.0;
        }
        let ti = ((v_t.max(0.0) / VT_STEP).floor() as usize).min(self.nt - 1);
        let fv = v0 / V_STEP;
        let vi = (fv.floor() as usize).min(self.nv - 2);
        let wv = fv - vi as f64;
        let a0 = a0.clamp(0.0, self.a_levels[2]);
        let (ai, wa) = if a0 <= self.a_levels[1] {
            (0, a0 / self.a_levels[1].max(1e-12))
        } else {
            (1, (a0 - self.a_levels[1]) / (self.a_levels[2] - self.a_levels[1]).max(1e-12))
        };
        let lerp_v = |a: usize| self.at(a, vi, ti) * (1.0 - wv) + self.at(a, vi + 1, ti) * wv;
        lerp_v(ai) * (1.0 - wa) + lerp_v(ai + 1) * wa
    }

    /// What a stored table must have been built from: the table format and
    /// solver version, the grid, and the controller's parameters.
    pub fn key(p: &PidParams) -> String {
        let params = serde_json::to_string(p).unwrap_or_default();
        let text = format!("{TABLE_VERSION}|{V_STEP}|{VT_STEP}|{V_MAX}|{AIM_MARGIN_MPS}|{params}");
        crate::digest::sha256_hex(text.as_bytes())
    }

    /// `MAGIC, key (64 hex), nv, nt (u64 LE), a_levels, table (f64 LE), SHA-256 of all before`.
    pub fn to_bytes(&self, key: &str) -> Vec<u8> {
        let mut b = Vec::with_capacity(128 + 8 * self.table.len());
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(key.as_bytes());
        b.extend_from_slice(&(self.nv as u64).to_le_bytes());
        b.extend_from_slice(&(self.nt as u64).to_le_bytes());
        for x in self.a_levels.iter().chain(&self.table) {
            b.extend_from_slice(&x.to_le_bytes());
        }
        let digest = sha2::Sha256::digest(&b);
        b.extend_from_slice(&digest);
        b
    }

    /// A stored table, if it is intact and was built for `key`.
    pub fn from_bytes(bytes: &[u8], key: &str) -> Result<RequiredDistance, String> {
        let head = MAGIC.len() + 64 + 16;
        if bytes.len() < head + 24 + 32 || !bytes.starts_with(MAGIC) {
            return Err("not a stored table".into());
        }
        let (body, digest) = bytes.split_at(bytes.len() - 32);
        if sha2::Sha256::digest(body).as_slice() != digest {
            return Err("checksum mismatch".into());
        }
        if &body[MAGIC.len()..MAGIC.len() + 64] != key.as_bytes() {
            return Err("built for other parameters".into());
        }
        let u = |o: usize| u64::from_le_bytes(body[o..o + 8].try_into().unwrap_or([0; 8])) as usize;
        let (nv, nt) = (u(MAGIC.len() + 64), u(MAGIC.len() + 72));
        let floats: Vec<f64> = body[head..].chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect();
        if nv != (V_MAX / V_STEP) as usize + 1 || nt != (V_MAX / VT_STEP) as usize + 1 || floats.len() != 3 + 3 * nv * nt {
            return Err("wrong dimensions".into());
        }
        Ok(RequiredDistance { nv, nt, a_levels: [floats[0], floats[1], floats[2]], table: floats[3..].to_vec() })
    }

    /// Look-ahead horizon: the worst-case (a0 = a_max) distance to halt from v.
    pub fn horizon(&self, v: f64) -> f64 {
        self.required(v, self.a_levels[2], 0.0) + 5.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn required_distance_grows_with_speed_and_initial_acceleration() {
        let p = PidParams::default();
        let lut = RequiredDistance::build(&p);
        let d10 = lut.required(10.0, 0.0, 0.0);
        let d20 = lut.required(20.0, 0.0, 0.0);
        assert!(d20 > d10 && d10 > 10.0 * 10.0 / 8.0, "{d10} {d20}");
        assert!(lut.required(20.0, 2.0, 0.0) > d20);
        // Physical bound: braking from 20 m/s at 4 m/s² alone takes 50 m.
        assert!(d20 > 50.0 && d20 < 80.0, "{d20}");
        // A slowdown is entered no earlier than the lag-dominated law needs:
        // at 20 m/s every target needs tens of metres, none more than ~1.5 stops.
        for vt in [5.0, 10.0, 15.0, 19.0] {
            let d = lut.required(20.0, 0.0, vt);
            assert!(d > 10.0 && d < 1.5 * d20, "{vt}: {d}");
        }
        assert_eq!(lut.required(5.0, 0.0, 8.0), 0.0);
        // Stored and read back: identical; damaged or for other parameters: refused.
        let key = RequiredDistance::key(&p);
        let bytes = lut.to_bytes(&key);
        assert_eq!(RequiredDistance::from_bytes(&bytes, &key).unwrap(), lut);
        let mut bad = bytes.clone();
        bad[bytes.len() / 2] ^= 1;
        assert!(RequiredDistance::from_bytes(&bad, &key).unwrap_err().contains("checksum"));
        let other = RequiredDistance::key(&PidParams { h_s: 0.005, ..p.clone() });
        assert!(RequiredDistance::from_bytes(&bytes, &other).unwrap_err().contains("other parameters"));
        assert!(RequiredDistance::from_bytes(&bytes[..100], &key).is_err());
        // The table entry really is enough: simulate at the interpolated distance.
        for (v0, vt) in [(13.9, 0.0), (22.2, 8.3), (8.0, 3.0)] {
            let d = lut.required(v0, 0.0, vt);
            let v = arrive_speed(&p, v0, 0.0, vt, d * 1.02 + 0.5);
            assert!(v <= vt + 1e-9, "{v0}→{vt}: {v} at {d}");
        }
    }
}

//! Physics checks of the VT-CPEM stage: bounds and identities that must hold
//! whatever the parameter values, plus golden Wh/km for the EPA cycles
//! recomputed here by hand from the paper's equations.

use std::path::Path;

use bev_batch::stages::energy::{regen_efficiency, simulate, EnergyInput, EnergyParams, EnergySummary};
use bev_batch::stages::kinematics::intervals;
use bev_batch::vehicle::{preset_text, Vehicle};

fn leaf() -> Vehicle {
    serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap()
}

struct Run {
    tr: bev_batch::stages::energy::EnergyTrace,
    s: EnergySummary,
    k: bev_batch::stages::kinematics::Intervals,
}

fn run(v: &Vehicle, p: &EnergyParams, t: &[f64], speed: &[f64], grade: &[f64]) -> Run {
    let k = intervals(t, speed).unwrap();
    let input = EnergyInput {
        time_s: t,
        dt_s: &k.dt_s,
        speed_mean_mps: &k.speed_mean_mps,
        accel_mps2: &k.accel_mps2,
        distance_m: &k.distance_m,
        grade,
    };
    let (tr, s) = simulate(v, p, &input).unwrap();
    Run { tr, s, k }
}

fn cycle(name: &str) -> (Vec<f64>, Vec<f64>) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/cycles").join(format!("{name}.csv"));
    let text = std::fs::read_to_string(path).unwrap();
    let mut t = Vec::new();
    let mut v = Vec::new();
    for line in text.lines().skip(1) {
        let mut f = line.split(',');
        t.push(f.next().unwrap().parse().unwrap());
        v.push(f.next().unwrap().parse().unwrap());
    }
    (t, v)
}

fn parts_sum(s: &EnergySummary) -> f64 {
    s.aero_wh + s.rolling_wh + s.grade_wh + s.inertia_wh + s.aux_wh - s.regen_wh
}

#[test]
fn flat_cruise_gives_constant_power() {
    let v = leaf();
    let t: Vec<f64> = (0..200).map(|i| i as f64).collect();
    let speed = vec![20.0; 200];
    let r = run(&v, &EnergyParams::default(), &t, &speed, &vec![0.0; 200]);
    let expect_wheel = 0.5 * 1.2256 * 2.3316 * 0.28 * 400.0 * 20.0 + 1521.0 * 9.8066 * (4.575 + 0.0328 * 72.0) * 1.75 / 1000.0 * 20.0;
    let expect_batt = (expect_wheel / (0.92 * 0.91) + 700.0) / 0.90;
    for i in 1..200 {
        assert!((r.tr.p_wheel_w[i] - expect_wheel).abs() < 1e-9, "row {i}: {}", r.tr.p_wheel_w[i]);
        assert!((r.tr.p_batt_w[i] - expect_batt).abs() < 1e-9);
    }
    // SOC falls linearly on a flat cruise.
    let d: Vec<f64> = r.tr.soc.windows(2).skip(1).map(|w| w[0] - w[1]).collect();
    assert!(d.iter().all(|x| (x - d[0]).abs() < 1e-12 && *x > 0.0));
    assert!(r.s.regen_wh == 0.0 && r.s.inertia_wh == 0.0 && r.s.grade_wh == 0.0);
}

#[test]
fn closed_cycle_inertial_energy_is_zero_before_efficiencies() {
    let v = leaf();
    for name in ["udds", "hwfet", "us06"] {
        let (t, speed) = cycle(name);
        assert_eq!(speed[0], speed[speed.len() - 1], "{name} is not closed");
        let r = run(&v, &EnergyParams::default(), &t, &speed, &vec![0.0; t.len()]);
        let wheel_inertia_j: f64 = (0..t.len()).map(|i| r.tr.f_inertia_n[i] * r.k.speed_mean_mps[i] * r.k.dt_s[i]).sum();
        let scale: f64 = (0..t.len()).map(|i| (r.tr.f_inertia_n[i] * r.k.speed_mean_mps[i] * r.k.dt_s[i]).abs()).sum();
        assert!(wheel_inertia_j.abs() < 1e-9 * scale, "{name}: {wheel_inertia_j} J of {scale}");
    }
}

#[test]
fn downhill_deceleration_regenerates_and_constant_speed_descent_does_not() {
    let v = leaf();
    let n = 60;
    let t: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let grade = vec![-0.08; n];
    // Coasting down a hill while slowing from 15 to 12 m/s: a < 0 and the wheels push back.
    let speed: Vec<f64> = (0..n).map(|i| 15.0 - 3.0 * i as f64 / (n - 1) as f64).collect();
    let p = EnergyParams { soc_start: 0.5, ..Default::default() };
    let r = run(&v, &p, &t, &speed, &grade);
    assert!(r.s.regen_wh > 0.0);
    assert!(r.tr.p_batt_w[1..].iter().all(|&x| x < 0.0), "battery is charged on every interval");
    assert!(r.s.soc_end > 0.5);
    let a: f64 = -3.0 / (n - 1) as f64;
    let eta_rb = (-0.0411_f64 / a.abs()).exp();
    assert!((regen_efficiency(&v, a) - eta_rb).abs() < 1e-15);
    let i = 10;
    let expect = (r.tr.p_wheel_w[i] * eta_rb * 0.92 * 0.91 + 700.0) * 0.90;
    assert!((r.tr.p_batt_w[i] - expect).abs() < 1e-9);

    // The paper's η_rb is 0 for a ≥ 0: a constant-speed descent recovers nothing.
    let r = run(&v, &p, &t, &vec![15.0; n], &grade);
    assert!(r.tr.p_wheel_w[5] < 0.0);
    assert!(r.tr.p_motor_w[5] == 0.0 && (r.tr.p_batt_w[5] - 700.0 / 0.9).abs() < 1e-9);
}

#[test]
fn regen_efficiency_is_clamped_to_the_vehicle_maximum() {
    let mut v = leaf();
    v.regen_eta_max = 0.5;
    assert_eq!(regen_efficiency(&v, -4.0), 0.5);
    assert!(regen_efficiency(&v, -0.01) < 0.5);
    assert_eq!(regen_efficiency(&v, 0.0), 0.0);
}

#[test]
fn soc_stays_within_bounds_and_reports_hits() {
    let mut v = leaf();
    v.battery_capacity_wh = 300.0;
    let (t, speed) = cycle("us06");
    let r = run(&v, &EnergyParams::default(), &t, &speed, &vec![0.0; t.len()]);
    assert!(r.s.soc_hit_min, "a 300 Wh battery cannot do US06");
    assert!(r.tr.soc.iter().all(|&s| (0.2..=0.95).contains(&s)));
    assert_eq!(r.s.soc_min, 0.2);
    assert!(r.tr.soc_clamped.iter().any(|&c| c));
    // Energy is integrated from demand, not from the clamped SOC.
    assert!(r.s.energy_wh > 300.0 * 0.75);

    // Regeneration with a full battery hits the upper bound.
    let n = 30;
    let t: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let speed: Vec<f64> = (0..n).map(|i| 20.0 - 0.3 * i as f64).collect();
    let r = run(&leaf(), &EnergyParams::default(), &t, &speed, &vec![-0.1; n]);
    assert!(r.s.soc_hit_max && !r.s.soc_hit_min);
    assert!(r.tr.soc.iter().all(|&s| s <= 0.95));
}

#[test]
fn attribution_sums_to_battery_energy() {
    let v = leaf();
    for name in ["udds", "hwfet", "us06"] {
        let (t, speed) = cycle(name);
        let grade: Vec<f64> = (0..t.len()).map(|i| 0.06 * (i as f64 / 40.0).sin()).collect();
        let r = run(&v, &EnergyParams::default(), &t, &speed, &grade);
        let diff = (parts_sum(&r.s) - r.s.energy_wh).abs();
        assert!(diff < 1e-9 * r.s.energy_wh.abs().max(1.0), "{name}: {diff}");
        assert!(r.s.regen_wh > 0.0 && r.s.aero_wh > 0.0 && r.s.rolling_wh > 0.0);
        let dt: f64 = r.k.dt_s.iter().sum();
        assert!((r.s.aux_wh - 700.0 * dt / 3600.0 / 0.9).abs() < 0.7 * 700.0 * dt / 3600.0 * 0.2);
    }
}

#[test]
fn c1_speed_unit_is_honoured() {
    let mut v = leaf();
    let t: Vec<f64> = (0..10).map(|i| i as f64).collect();
    let a = run(&v, &EnergyParams::default(), &t, &[10.0; 10], &[0.0; 10]);
    v.rolling.c1_speed_unit = bev_batch::vehicle::SpeedUnit::Mps;
    let b = run(&v, &EnergyParams::default(), &t, &[10.0; 10], &[0.0; 10]);
    let fa = 1521.0 * 9.8066 * (4.575 + 0.0328 * 36.0) * 1.75 / 1000.0;
    let fb = 1521.0 * 9.8066 * (4.575 + 0.0328 * 10.0) * 1.75 / 1000.0;
    assert!((a.tr.f_rolling_n[3] - fa).abs() < 1e-9 && (b.tr.f_rolling_n[3] - fb).abs() < 1e-9);
}

/// The paper's equations written out once more, independently of the crate,
/// with the Leaf parameters of Fiori et al. (2016).
fn wh_per_km_by_hand(t: &[f64], v: &[f64]) -> f64 {
    let (m, g, rho, af, cd, cr, c1, c2) = (1521.0, 9.8066, 1.2256, 2.3316, 0.28, 1.75, 0.0328, 4.575);
    let (eta_d, eta_m, eta_b, alpha, aux) = (0.92, 0.91, 0.90, 0.0411, 700.0);
    let (mut e_j, mut d_m) = (0.0_f64, 0.0_f64);
    for i in 1..t.len() {
        let dt = t[i] - t[i - 1];
        let vm = (v[i] + v[i - 1]) / 2.0;
        let a = (v[i] - v[i - 1]) / dt;
        let f = m * a + 0.5 * rho * af * cd * vm * vm + m * g * (c2 + c1 * vm * 3.6) * cr / 1000.0;
        let pw = f * vm;
        let pm = if pw >= 0.0 {
            pw / (eta_d * eta_m)
        } else {
            let eta_rb = if a < 0.0 { f64::min((-alpha / a.abs()).exp(), 1.0) } else { 0.0 };
            pw * eta_rb * eta_d * eta_m
        };
        let pb = if pm + aux >= 0.0 { (pm + aux) / eta_b } else { (pm + aux) * eta_b };
        e_j += pb * dt;
        d_m += vm * dt;
    }
    e_j / 3600.0 / (d_m / 1000.0)
}

#[test]
fn golden_wh_per_km_for_the_epa_cycles() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/epa_cycles.yaml");
    let p = bev_batch::config::load_pipeline(&pipeline).unwrap();
    let opts = bev_batch::pipeline::RunOptions { out: Some(dir.path().to_path_buf()), jobs: Some(2), ..Default::default() };
    let report = bev_batch::pipeline::run(&p, &opts).unwrap();
    assert_eq!(report.items_failed, 0);
    let df = bev_batch::output::read_parquet(&dir.path().join("aggregates.parquet")).unwrap();
    let routes = df.column("route_id").unwrap().str().unwrap().clone();
    let vehicles = df.column("vehicle_id").unwrap().str().unwrap().clone();
    let whkm = df.column("wh_per_km").unwrap().f64().unwrap().clone();
    let dist = df.column("distance_km").unwrap().f64().unwrap().clone();
    // Golden values: the hand computation above, recorded once and checked
    // against a third implementation in Python (Leaf, VT-CPEM,
    // 700 W auxiliaries; FASTSim's 30 kWh Leaf without our aux load gives
    // 99.6 / 127.2 / 175.0 Wh/km, see docs/energy.md).
    let golden = [("udds", 147.395, 11.99), ("hwfet", 162.334, 16.507), ("us06", 228.411, 12.888)];
    for (name, gold, km) in golden {
        let (t, v) = cycle(name);
        let by_hand = wh_per_km_by_hand(&t, &v);
        let i = (0..df.height()).find(|&i| routes.get(i) == Some(name) && vehicles.get(i) == Some("leaf")).unwrap();
        let engine = whkm.get(i).unwrap();
        assert!((engine - by_hand).abs() < 1e-9 * by_hand, "{name}: engine {engine} vs hand {by_hand}");
        assert!((by_hand - gold).abs() < 0.001, "{name}: {by_hand} drifted from the golden {gold}");
        assert!((dist.get(i).unwrap() - km).abs() < 0.01, "{name} distance");
    }
}

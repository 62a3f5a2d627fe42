//! criterion benches of the per-route kernels, on the demo's urban route (its
//! features from the committed cache): the PID tracker, the VT-CPEM energy
//! pass, the driver-model window filling and the zero-phase filter.
//! Throughput is in metres of route. `cargo bench --bench kernels`.

use std::collections::HashMap;
use std::hint::black_box;
use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use bev_batch::driver::contract::Contract;
use bev_batch::driver::filter::filtfilt;
use bev_batch::driver::windows::{fill_window, window_starts, RouteInputs};
use bev_batch::dynamics::command::{simulate, RouteInput};
use bev_batch::dynamics::PidParams;
use bev_batch::stages::energy::{simulate as energy, EnergyInput, EnergyParams};
use bev_batch::stages::kinematics::intervals;
use bev_batch::stages::pid::lut_for;
use bev_batch::stages::reference::{reference, RefInput, ReferenceParams};
use bev_batch::vehicle::{preset_text, Vehicle};
use polars::prelude::DataFrame;

/// The urban route's grid from the committed cache.
fn urban() -> DataFrame {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/cache");
    let mut best: Option<DataFrame> = None;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            if m["kind"] == "features" {
                let df = bev_batch::output::read_parquet(&p.with_extension("parquet")).unwrap();
                // The route with the most traffic signals is the urban one.
                let sig = |d: &DataFrame| d.column("traffic_signal").unwrap().bool().unwrap().sum().unwrap_or(0);
                if best.as_ref().is_none_or(|b| sig(&df) > sig(b)) {
                    best = Some(df);
                }
            }
        }
    }
    best.unwrap()
}

fn f(g: &DataFrame, c: &str) -> Vec<f64> {
    g.column(c).unwrap().f64().unwrap().into_no_null_iter().collect()
}
fn b(g: &DataFrame, c: &str) -> Vec<bool> {
    g.column(c).unwrap().bool().unwrap().iter().map(|x| x.unwrap_or(false)).collect()
}

fn kernels(c: &mut Criterion) {
    let g = urban();
    let n = g.height();
    let (sig, st, y) = (b(&g, "traffic_signal"), b(&g, "stop_sign"), b(&g, "yield_sign"));
    let sp: Vec<bool> = (0..n).map(|i| sig[i] || st[i] || y[i]).collect();
    let (lim, es, cu, hc, inter) =
        (f(&g, "speed_limit_kph"), f(&g, "edge_speed_kph"), f(&g, "curvature"), f(&g, "heading_change_deg"), b(&g, "intersection"));
    let x = RefInput {
        speed_limit_kph: &lim,
        edge_speed_kph: &es,
        curvature: &cu,
        stop_point: &sp,
        intersection: &inter,
        heading_change_deg: &hc,
    };
    let (_, ty, tr) = reference(&ReferenceParams::default(), &x);
    let stop: Vec<bool> = ty.iter().map(|&t| t == 3).collect();
    let p = PidParams::default();
    let lut = lut_for(&p);
    let route = RouteInput { v_track_mps: &tr, stop: &stop };

    let mut grp = c.benchmark_group("kernels");
    grp.throughput(Throughput::Elements(n as u64));
    grp.bench_function("pid_simulate_urban_route", |bch| bch.iter(|| simulate(&p, &lut, black_box(&route), 0.1).unwrap()));

    let r = simulate(&p, &lut, &route, 0.1).unwrap();
    let t: Vec<f64> = r.series.iter().map(|s| s[0]).collect();
    let v: Vec<f64> = r.series.iter().map(|s| s[2]).collect();
    let grade = f(&g, "grade");
    let gr: Vec<f64> = r.series.iter().map(|s| grade[(s[1] as usize).min(n - 1)]).collect();
    let k = intervals(&t, &v).unwrap();
    let veh: Vehicle = serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap();
    let input = EnergyInput {
        time_s: &t,
        dt_s: &k.dt_s,
        speed_mean_mps: &k.speed_mean_mps,
        accel_mps2: &k.accel_mps2,
        distance_m: &k.distance_m,
        grade: &gr,
    };
    grp.bench_function("energy_vtcpem_urban_route", |bch| bch.iter(|| energy(&veh, &EnergyParams::default(), black_box(&input)).unwrap()));

    // The paper's road features, identity scalers: the cost is the copying.
    let road = [
        "speed_limit_kph",
        "edge_speed_kph",
        "curvature",
        "grade",
        "heading_change_deg",
        "dist_next_stop_m",
        "dist_prev_stop_m",
        "traffic_signal",
        "stop_sign",
        "yield_sign",
        "intersection",
        "roundabout",
        "limit_type",
    ];
    let mut scaler: HashMap<String, [f64; 2]> = HashMap::new();
    for s in [
        "v_mps",
        "a_mps2",
        "speed_limit_kph",
        "edge_speed_kph",
        "curvature",
        "grade",
        "heading_change_deg",
        "dist_next_stop_m",
        "dist_prev_stop_m",
    ] {
        scaler.insert(s.into(), [0.0, 1.0]);
    }
    let meta: HashMap<String, String> = [
        ("contract", "driver-v1".to_string()),
        ("driver_id", "bench".into()),
        ("past_m", "50".into()),
        ("future_m", "100".into()),
        ("stride_m", "10".into()),
        ("vehicle_features", "v_mps,a_mps2".into()),
        ("road_features", road.join(",")),
        ("scaler", serde_json::to_string(&scaler).unwrap()),
        ("output", "v_mps".into()),
    ]
    .into_iter()
    .map(|(k, v)| (format!("bev_batch.{k}"), v))
    .collect();
    let contract = Contract::from_metadata(&meta).unwrap();
    let inputs = RouteInputs { v_mps: tr.clone(), a_mps2: vec![0.0; n], road: road.iter().map(|_| f(&g, "grade")).collect() };
    let (np, nr) = (contract.n_past(), contract.n_road());
    let starts: Vec<usize> = window_starts(n, &contract).collect();
    let mut past = vec![0f32; starts.len() * (contract.past_m + 1) * np];
    let mut fut = vec![0f32; starts.len() * contract.future_m * nr];
    grp.bench_function("windows_fill_urban_route", |bch| {
        bch.iter(|| {
            for (w, &i) in starts.iter().enumerate() {
                let pa = &mut past[w * (contract.past_m + 1) * np..(w + 1) * (contract.past_m + 1) * np];
                let fu = &mut fut[w * contract.future_m * nr..(w + 1) * contract.future_m * nr];
                fill_window(&inputs, &contract, i, pa, fu);
            }
            black_box(&past);
        })
    });
    grp.bench_function("filtfilt_urban_route", |bch| bch.iter(|| filtfilt(black_box(&tr), 0.1)));
    grp.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);

//! `just bench`: the BiLSTM driver stage on both runtimes (native kernels and
//! ONNX Runtime) against this machine's SGEMM peak.
//!
//! The peak is a 1024³ float32 MatMul through ONNX Runtime (MLAS); the model
//! is the paper's architecture (tests/fixtures/models/paper_arch.onnx), for
//! batch sizes 64 … 4096 and 1–2 threads (intra-op threads for ONNX Runtime,
//! a rayon pool for the native kernels). FLOPs per window come from the model's metadata (2 ×
//! multiply-adds of the LSTM gates and dense layers; element-wise gate
//! activations are not counted). Prints windows/s, GFLOP/s and the ratio, and
//! where the rest of a driver stage's time goes (input filling, stitching,
//! filtering) on synthetic routes.

use std::path::Path;
use std::time::Instant;

use bev_batch::driver::batch::{predict_routes, Rollout, Seams};
use bev_batch::driver::model::environment;
use bev_batch::driver::windows::RouteInputs;
use bev_batch::driver::{DriverModel, Runtime};
use ort::session::Session;
use ort::value::TensorRef;

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models").join(name)
}

/// Best-of-`reps` seconds of `f`.
fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn sgemm_gflops(threads: usize) -> f64 {
    let env = environment().expect("ONNX Runtime (run `just setup`)");
    let mut s = Session::builder(env)
        .and_then(|b| Ok(b.with_intra_threads(threads)?))
        .and_then(|mut b| b.commit_from_file(fixture("sgemm_1024.onnx")))
        .expect("sgemm model");
    let n = 1024usize;
    let a: Vec<f32> = (0..n * n).map(|i| ((i % 97) as f32) * 0.01).collect();
    let b: Vec<f32> = (0..n * n).map(|i| ((i % 89) as f32) * 0.01).collect();
    let secs = best(8, || {
        let ta = TensorRef::from_array_view(([n, n], &*a)).unwrap();
        let tb = TensorRef::from_array_view(([n, n], &*b)).unwrap();
        let out = s.run(ort::inputs!["a" => ta, "b" => tb]).unwrap();
        std::hint::black_box(out[0].try_extract_tensor::<f32>().unwrap().1[0]);
    });
    2.0 * (n as f64).powi(3) / secs / 1e9
}

fn main() {
    println!("driver model inference (paper architecture), native kernels and ONNX Runtime, vs ONNX Runtime's SGEMM peak");
    println!("{:>7} {:>7} {:>6} {:>12} {:>10} {:>10} {:>8}", "runtime", "threads", "batch", "windows/s", "GFLOP/s", "peak", "ratio");
    for threads in [1usize, 2] {
        let peak = sgemm_gflops(threads);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        for rt in [Runtime::Ort, Runtime::Native] {
            let m = DriverModel::load_with(&fixture("paper_arch.onnx"), threads, rt).expect("paper_arch.onnx");
            let c = &m.contract;
            let flops = c.flops_per_window.expect("flops_per_window metadata");
            for batch in [64usize, 256, 1024, 4096] {
                let past: Vec<f32> = (0..batch * (c.past_m + 1) * c.n_past()).map(|i| ((i % 13) as f32 - 6.0) * 0.1).collect();
                let future: Vec<f32> = (0..batch * c.future_m * c.n_road()).map(|i| ((i % 11) as f32 - 5.0) * 0.1).collect();
                let reps = (8192 / batch).clamp(2, 16);
                let secs = best(reps, || {
                    std::hint::black_box(pool.install(|| m.predict(&past, &future, batch).unwrap()));
                });
                let wps = batch as f64 / secs;
                let gf = wps * flops / 1e9;
                println!("{:>7} {threads:>7} {batch:>6} {wps:>12.0} {gf:>10.1} {peak:>10.1} {:>7.1}%", rt.name(), 100.0 * gf / peak);
            }
        }
    }

    // Where a driver stage's time goes besides the model: 40 routes of 2–5 km.
    let m = DriverModel::load(&fixture("paper_arch.onnx"), 2).unwrap();
    let routes: Vec<Result<RouteInputs, String>> = (0..40)
        .map(|r| {
            let n = 2000 + 75 * r;
            Ok(RouteInputs {
                v_mps: (0..n).map(|i| 10.0 + 3.0 * ((i + r) as f64 / 50.0).sin()).collect(),
                a_mps2: (0..n).map(|i| 0.3 * ((i + r) as f64 / 50.0).cos()).collect(),
                road: (0..m.contract.n_road()).map(|f| (0..n).map(|i| ((i * (f + 1)) % 17) as f64).collect()).collect(),
            })
        })
        .collect();
    let km: f64 = routes.iter().map(|r| r.as_ref().unwrap().len() as f64 / 1000.0).sum();
    let t = Instant::now();
    let (_, s) = predict_routes(&m, &routes, 1024, 0.1, 15, Rollout::Pid, Seams::First);
    let wall = t.elapsed().as_secs_f64();
    println!(
        "\ndriver stage, {km:.0} route-km, {} windows in {} calls, 2 threads: {wall:.2} s = {:.0} route-km/s; \
         model {:.1} %, filling/stitching/filtering {:.1} %",
        s.windows,
        s.calls,
        km / wall,
        100.0 * s.model_s / wall,
        100.0 * s.prep_s / wall
    );
}

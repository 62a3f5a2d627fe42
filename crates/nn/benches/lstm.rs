//! `just bench` (part): the driver model's compute, native kernels against
//! ONNX Runtime, on the shipped model (`models/generic.onnx`, the paper's
//! architecture), in one run on one machine:
//!
//! - the machine's FMA peak, measured (an AVX-512 / AVX2 FMA loop with
//!   enough independent accumulators to fill the pipelines), 1 and 2 threads;
//! - inference windows/s, native and ONNX Runtime, batch 64–4096, 1–2
//!   threads, with native GFLOP/s (the graph's FLOPs per window) and its
//!   share of the FMA peak;
//! - training windows/s (forward + backward + Adam, batch 64 in sub-batches
//!   of 16, as `bev-batch train`), 1–2 threads.
//!
//! Prints a table; nothing is asserted (these machines are noisy).
//!
//!     cargo bench -p bev-nn --bench lstm

use std::path::PathBuf;
use std::time::Instant;

use bev_nn::adam::Adam;
use bev_nn::{DriverNet, Dropout};
use rayon::prelude::*;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn ort_library() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return PathBuf::from(p);
    }
    let home = std::env::var_os("BEV_BATCH_HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache/bev-batch"));
    home.join("onnxruntime-1.31.1/libonnxruntime.so.1.31.1")
}

/// (median, least) seconds of `reps` runs of `f` (after one warm-up). The
/// least is what the share of the peak uses: the peak is a best of 5 too,
/// and on a shared machine noise only ever slows a run down, so best against
/// best compares like with like; the median is printed beside it.
fn times(reps: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[t.len() / 2], t[0])
}

/// Least seconds of `reps` runs of `f`: for the peak, which noise only lowers.
fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// GFLOP/s of a register-resident FMA loop on one thread (best of 5).
fn fma_peak_1() -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        #[target_feature(enable = "avx512f")]
        fn run(iters: u64) -> f32 {
            use std::arch::x86_64::*;
            let mut a = [_mm512_set1_ps(1.0); 12];
            let (m, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
            for _ in 0..iters {
                for x in a.iter_mut() {
                    *x = _mm512_fmadd_ps(*x, m, c);
                }
            }
            a.iter().map(|x| _mm512_reduce_add_ps(*x)).sum()
        }
        let iters = 20_000_000u64;
        // SAFETY: the CPU has AVX-512F.
        let s = best(5, || {
            std::hint::black_box(unsafe { run(iters) });
        });
        return (iters * 12 * 16 * 2) as f64 / s / 1e9;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        #[target_feature(enable = "avx2,fma")]
        fn run(iters: u64) -> f32 {
            use std::arch::x86_64::*;
            let mut a = [_mm256_set1_ps(1.0); 12];
            let (m, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
            for _ in 0..iters {
                for x in a.iter_mut() {
                    *x = _mm256_fmadd_ps(*x, m, c);
                }
            }
            let mut o = [0f32; 8];
            // SAFETY: o has 8 lanes.
            unsafe { _mm256_storeu_ps(o.as_mut_ptr(), a[0]) };
            o.iter().sum()
        }
        let iters = 20_000_000u64;
        // SAFETY: the CPU has AVX2 and FMA.
        let s = best(5, || {
            std::hint::black_box(unsafe { run(iters) });
        });
        return (iters * 12 * 8 * 2) as f64 / s / 1e9;
    }
    f64::NAN
}

fn pool(t: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(t).build().expect("thread pool")
}

fn inputs(n: usize, tp: usize, np: usize, tf: usize, nr: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut x = 0x1234_5678u64;
    let mut rnd = || {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((x >> 33) as f64 / (1u64 << 31) as f64 * 4.0 - 2.0) as f32
    };
    let past = (0..n * tp * np).map(|_| rnd()).collect();
    let fut = (0..n * tf * nr).map(|_| rnd()).collect();
    let tgt = (0..n * tf).map(|_| rnd()).collect();
    (past, fut, tgt)
}

/// Timed runs per configuration and engine.
const REPS: usize = 7;

fn main() {
    let model = root().join("models/generic.onnx");
    let bytes = std::fs::read(&model).expect("models/generic.onnx");
    let imported = bev_nn::onnx::import(&bev_nn::proto::decode(&bytes).expect("ONNX")).expect("the paper's architecture");
    let net: DriverNet = imported.net;
    let (tp, tf, np, nr) = (imported.past_steps, imported.future_steps, net.arch.n_past(), net.arch.n_road);
    let flops = net.flops_per_window(tp, tf);
    println!("bev-nn bench: {} ({:.1} MFLOP per window), cell kernels: {}", model.display(), flops / 1e6, bev_nn::kernels::isa_name());

    let peak1 = fma_peak_1();
    let peak2 = pool(2).install(|| (0..2).into_par_iter().map(|_| fma_peak_1()).sum::<f64>());
    println!("FMA peak (measured): {peak1:.0} GFLOP/s on 1 thread, {peak2:.0} GFLOP/s on 2");

    // ONNX Runtime, as the engine loads it.
    let ort_env = ort::init_from(ort_library()).ok().and_then(|b| b.with_name("bench").build().ok());
    if ort_env.is_none() {
        println!("ONNX Runtime not found at {} (run `just setup`): native figures only", ort_library().display());
    }
    println!("\n(best of {REPS} runs each; the median in brackets)\n");
    println!("| threads | batch | native windows/s | ONNX Runtime windows/s | native / ORT | native GFLOP/s | % of FMA peak |");
    println!("|---|---|---|---|---|---|---|");
    let nmax = 4096;
    let (past, fut, tgt) = inputs(nmax, tp, np, tf, nr);
    // `cargo bench -p bev-nn --bench lstm -- training`: the training table only.
    let inference = !std::env::args().any(|a| a == "training");
    for threads in [1usize, 2].into_iter().filter(|_| inference) {
        let p = pool(threads);
        let peak = if threads == 1 { peak1 } else { peak2 };
        let mut session = ort_env.as_ref().and_then(|env| {
            ort::session::Session::builder(env)
                .and_then(|b| Ok(b.with_intra_threads(threads)?))
                .and_then(|b| Ok(b.with_inter_threads(1)?))
                .and_then(|mut b| b.commit_from_memory(&bytes))
                .ok()
        });
        for batch in [64usize, 256, 1024, 4096] {
            let (pp, ff) = (&past[..batch * tp * np], &fut[..batch * tf * nr]);
            let (nm, nb) = times(REPS, || {
                std::hint::black_box(p.install(|| net.predict(pp, ff, batch, tp, tf, bev_nn::net::PREDICT_CHUNK)));
            });
            let ort_s = session.as_mut().map(|sess| {
                times(REPS, || {
                    let a = ort::value::TensorRef::from_array_view(([batch, tp, np], pp)).expect("past");
                    let b = ort::value::TensorRef::from_array_view(([batch, tf, nr], ff)).expect("future");
                    let out = sess.run(ort::inputs!["past" => a, "future" => b]).expect("ORT run");
                    std::hint::black_box(out);
                })
            });
            let w = |s: f64| batch as f64 / s;
            let gf = |s: f64| w(s) * flops / 1e9;
            let share = |s: f64| 100.0 * gf(s) / peak;
            let native = format!("{:.0} ({:.0})", w(nb), w(nm));
            let (ort_col, ratio) = match ort_s {
                Some((om, ob)) => (format!("{:.0} ({:.0})", w(ob), w(om)), format!("{:.2}× ({:.2}×)", ob / nb, om / nm)),
                None => ("–".into(), "–".into()),
            };
            println!(
                "| {threads} | {batch} | {native} | {ort_col} | {ratio} | {:.0} ({:.0}) | {:.0} % ({:.0} %) |",
                gf(nb),
                gf(nm),
                share(nb),
                share(nm)
            );
        }
    }

    // Training: every (threads, sub-batch) once per round, rounds
    // interleaved, so a slow spell of a shared machine lands on all of them.
    // One pool, network and optimizer per case, warmed up once.
    let cases = [(1usize, 16usize), (1, 8), (2, 16), (2, 8)];
    let b = 64;
    let mut setups: Vec<_> = cases.iter().map(|&(threads, _)| (pool(threads), net.clone(), Adam::new(net.p.len(), 1e-4, 1e-7))).collect();
    let mut runs: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    for round in 0..=REPS {
        for (k, &(_, sub)) in cases.iter().enumerate() {
            let (p, n2, adam) = &mut setups[k];
            let start = Instant::now();
            p.install(|| {
                let (_, g) = n2.loss_and_grad(
                    &past[..b * tp * np],
                    &fut[..b * tf * nr],
                    &tgt[..b * tf],
                    b,
                    tp,
                    tf,
                    Some(Dropout { rate: 0.25, seed: 1 }),
                    sub,
                );
                adam.step(&mut n2.p, &g);
            });
            if round > 0 {
                runs[k].push(start.elapsed().as_secs_f64());
            }
        }
    }
    println!("\n| threads | sub-batch | training windows/s (batch 64: forward + backward + Adam) |");
    println!("|---|---|---|");
    for (k, &(threads, sub)) in cases.iter().enumerate() {
        let t = &mut runs[k];
        t.sort_by(f64::total_cmp);
        println!("| {threads} | {sub} | {:.0} ({:.0}) |", b as f64 / t[0], b as f64 / t[t.len() / 2]);
    }
}

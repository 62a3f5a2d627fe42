//! The burn trainer as a frozen reference for the native trainer that
//! replaces it (run once, before burn leaves the tree):
//!
//! - `write_burn_reference`: loss and every parameter's gradient of the
//!   shipped `models/generic.onnx` weights on 3 fixed windows (no dropout),
//!   written to `tests/fixtures/nn/burn_reference.bin`;
//! - `burn_training_speed`: forward + backward + Adam windows per second at
//!   batch 64, the figure the native trainer is compared with.
//!
//!     cargo test --test burn_reference -- --ignored --nocapture

use std::path::PathBuf;

use bev_batch::training::export;
use burn::module::Module;
use burn::nn::DropoutConfig;
use burn::optim::{AdamConfig, GradientsParams, Optimizer};
use burn::tensor::{Device, Tensor, TensorData};

/// The inputs both trainers see: an LCG in [-2, 2] (past, then future, then target).
pub fn lcg_inputs(n: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut x = 0x00C0_FFEEu64;
    let mut rnd = || {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((x >> 33) as f64 / (1u64 << 31) as f64 * 4.0 - 2.0) as f32
    };
    let past = (0..n * 51 * 16).map(|_| rnd()).collect();
    let fut = (0..n * 100 * 14).map(|_| rnd()).collect();
    let tgt = (0..n * 100).map(|_| rnd()).collect();
    (past, fut, tgt)
}

#[test]
#[ignore]
fn write_burn_reference() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let device = Device::flex();
    let ad = device.clone().autodiff();
    let mut net = export::from_onnx(&root.join("models/generic.onnx"), &ad).unwrap();
    net.dropout = DropoutConfig::new(0.0).init();
    let n = 3;
    let (past, fut, tgt) = lcg_inputs(n);
    let p = Tensor::<3>::from_data(TensorData::new(past, [n, 51, 16]), &ad);
    let f = Tensor::<3>::from_data(TensorData::new(fut, [n, 100, 14]), &ad);
    let t = Tensor::<2>::from_data(TensorData::new(tgt, [n, 100]), &ad);
    let loss = (net.forward(p, f).reshape([n, 100]) - t).powi_scalar(2).mean();
    let l: f32 = loss.clone().into_scalar();
    let grads = loss.backward();
    let mut flat: Vec<f32> = Vec::new();
    let v2 = |x: Option<Tensor<2>>| x.unwrap().into_data().try_to_vec::<f32>().unwrap();
    for lstm in [&net.enc_p_fw, &net.enc_p_bw, &net.enc_f_fw, &net.enc_f_bw, &net.dec, &net.post_fw, &net.post_bw] {
        flat.extend(v2(lstm.w.val().grad(&grads)));
        flat.extend(v2(lstm.r.val().grad(&grads)));
        flat.extend(lstm.b.val().grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap());
    }
    for d in [&net.fuse1, &net.fuse2, &net.td] {
        flat.extend(d.w.val().grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap());
        flat.extend(d.b.val().grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap());
    }
    let mut b = Vec::new();
    b.extend_from_slice(b"BEVGRAD1");
    b.extend_from_slice(&(n as u64).to_le_bytes());
    b.extend_from_slice(&(l as f64).to_le_bytes());
    b.extend_from_slice(&(flat.len() as u64).to_le_bytes());
    for g in &flat {
        b.extend_from_slice(&g.to_le_bytes());
    }
    let out = root.join("tests/fixtures/nn/burn_reference.bin");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    std::fs::write(&out, b).unwrap();
    eprintln!("burn: loss {l}, {} gradient values → {}", flat.len(), out.display());
}

#[test]
#[ignore]
fn burn_training_speed() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let device = Device::flex();
    let ad = device.clone().autodiff();
    let mut net = export::from_onnx(&root.join("models/generic.onnx"), &ad).unwrap();
    let mut optim = AdamConfig::new().with_epsilon(1e-7).init();
    let n = 64;
    let (past, fut, tgt) = lcg_inputs(n);
    let steps = 4;
    let t0 = std::time::Instant::now();
    for _ in 0..steps {
        let p = Tensor::<3>::from_data(TensorData::new(past.clone(), [n, 51, 16]), &ad);
        let f = Tensor::<3>::from_data(TensorData::new(fut.clone(), [n, 100, 14]), &ad);
        let t = Tensor::<2>::from_data(TensorData::new(tgt.clone(), [n, 100]), &ad);
        let loss = (net.forward(p, f).reshape([n, 100]) - t).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-4, net, grads);
    }
    let s = t0.elapsed().as_secs_f64();
    eprintln!("burn trainer: {:.1} windows/s (batch {n}, {steps} steps, {s:.1} s)", (steps * n) as f64 / s);
    let _ = net.valid();
}

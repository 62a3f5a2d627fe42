//! bev-nn: the driver model's compute, written for the one network family
//! bev-batch runs (the paper's BiLSTM encoder–decoder), instead of a general
//! per-op framework.
//!
//! - [`kernels`]: the strided GEMM (the `gemm` crate) and the fused LSTM
//!   cell, forward and backward, vectorised by run-time CPU dispatch;
//! - [`lstm`]: one LSTM direction over a chunk of windows — one input
//!   projection GEMM over all steps, then per step one recurrent GEMM and
//!   one fused cell pass;
//! - [`net`]: the whole network, inference and training (tape + BPTT);
//! - [`adam`]: the optimizer over the flat parameter vector;
//! - [`onnx`], [`proto`]: ONNX export, and import that recognises the
//!   architecture from the graph (anything else stays on ONNX Runtime).
//!
//! It is a crate of its own so that it is compiled optimised even in the
//! debug profile (training runs in `just test` and `just train`), and so
//! that its benchmark builds without the engine.

pub mod adam;
pub mod kernels;
pub mod lstm;
pub mod net;
pub mod onnx;
pub mod proto;

pub use net::{Act, Arch, DriverNet, Dropout};

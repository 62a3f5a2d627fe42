#!/usr/bin/env python3
"""Build the ONNX driver models that bev-batch ships and tests with.

Every model follows the driver-model contract (docs/driver-models.md):
inputs `past` (N, 51, 2 + n_r) and `future` (N, 100, n_r), output `speed`
(N, 100, 1) in the standardized units of the `v_mps` scaler, and the
`bev_batch.*` metadata keys that make one file a complete driver model.

    python scripts/make_models.py            # writes models/ and tests/fixtures/models/

Written with the `onnx` helper API and numpy only; the output is
deterministic (fixed seeds), so rerunning it reproduces the committed files.

Models:
- models/calm.onnx, models/brisk.onnx: *analytic* persona drivers (not
  learned): a first-order follower of the tracked speed (`v_track_mps`) from
  the current speed, capped by the speed from which the persona can still stop
  at the next stop point with its comfortable deceleration. They stand in for
  trained drivers until recorded-trip training lands; their parameters are in
  their metadata.
- tests/fixtures/models/hold_last.onnx: repeats the last past speed (window
  stitching test); nan_probe.onnx: the same, NaN where a future grade < 0.
- tests/fixtures/models/paper_arch.onnx: the paper's architecture with seeded
  random weights (end-to-end and benchmark model).
- tests/fixtures/models/sgemm_1024.onnx: a 1024³ MatMul (machine peak in the bench).
- tests/fixtures/models/bad_*.onnx: contract violations for the load-time checks.
- tests/bad_inputs/models/*.onnx: the bad-input corpus's models (wrong shapes,
  dtypes, names, metadata; junk and truncated files), expected errors in
  tests/bad_inputs/models/expect.yaml.
"""
import json
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAST, FUTURE, STRIDE = 50, 100, 10
OPSET = 17

# The paper's road features (continuous ones standardized, categorical as they are).
PAPER_ROAD = [
    "speed_limit_kph", "edge_speed_kph", "curvature", "grade", "heading_change_deg",
    "dist_next_stop_m", "dist_prev_stop_m", "traffic_signal", "stop_sign", "yield_sign", "intersection",
    "roundabout", "limit_type",
]
CATEGORICAL = {"traffic_signal", "stop_sign", "yield_sign", "intersection", "roundabout", "link", "limit_type"}


def io(name, n_feat, steps):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", steps, n_feat])


def model(nodes, inits, road, scaler, meta, name, past_steps=PAST + 1, fut_steps=FUTURE, out_shape=None):
    g = helper.make_graph(
        nodes, name,
        [io("past", 2 + len(road), past_steps), io("future", len(road), fut_steps)],
        [helper.make_tensor_value_info("speed", TensorProto.FLOAT, out_shape or ["N", FUTURE, 1])],
        initializer=[numpy_helper.from_array(np.asarray(v, dtype=np.float32 if v.dtype.kind == "f" else v.dtype), k)
                     for k, v in inits.items()],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="bev-batch make_models.py")
    m.ir_version = 8
    props = {
        "bev_batch.contract": "driver-v1",
        "bev_batch.past_m": str(PAST),
        "bev_batch.future_m": str(FUTURE),
        "bev_batch.stride_m": str(STRIDE),
        "bev_batch.vehicle_features": "v_mps,a_mps2",
        "bev_batch.road_features": ",".join(road),
        "bev_batch.scaler": json.dumps(scaler, sort_keys=True),
        "bev_batch.output": "v_mps",
    }
    props.update(meta)
    helper.set_model_props(m, props)
    onnx.checker.check_model(m)
    return m


def identity_scaler(road):
    s = {"v_mps": [0.0, 1.0], "a_mps2": [0.0, 1.0]}
    s.update({f: [0.0, 1.0] for f in road if f not in CATEGORICAL})
    return s


def hold_last():
    road = ["v_track_mps", "grade"]
    nodes = [
        helper.make_node("Slice", ["past", "s_start", "s_end", "s_axes"], ["last"]),      # (N,1,1)
        helper.make_node("Slice", ["future", "f_start", "f_end", "f_axes"], ["f0"]),      # (N,100,1)
        helper.make_node("Mul", ["f0", "zero"], ["f0z"]),
        helper.make_node("Add", ["f0z", "last"], ["speed"]),
    ]
    inits = {
        "s_start": np.array([PAST, 0], np.int64), "s_end": np.array([PAST + 1, 1], np.int64),
        "s_axes": np.array([1, 2], np.int64),
        "f_start": np.array([0], np.int64), "f_end": np.array([1], np.int64), "f_axes": np.array([2], np.int64),
        "zero": np.array(0.0, np.float32),
    }
    scaler = {"v_mps": [8.0, 4.0], "a_mps2": [0.0, 1.0], "v_track_mps": [10.0, 5.0], "grade": [0.0, 0.05]}
    return model(nodes, inits, road, scaler, {"bev_batch.driver_id": "hold_last"}, "hold_last")


def nan_probe():
    """hold_last, but NaN wherever a future `grade` is negative (0·sqrt(−x)):
    a model that fails on one route only, for the isolation test."""
    m = hold_last()
    g = m.graph
    out = g.node[-1]
    out.output[0] = "held"
    g.node.extend([
        helper.make_node("Slice", ["future", "f_end", "g_end", "f_axes"], ["fg"]),
        helper.make_node("Sqrt", ["fg"], ["fg_sqrt"]),
        helper.make_node("Mul", ["fg_sqrt", "zero"], ["poison"]),
        helper.make_node("Add", ["held", "poison"], ["speed"]),
    ])
    g.initializer.append(numpy_helper.from_array(np.array([2], np.int64), "g_end"))
    for p in m.metadata_props:
        if p.key == "bev_batch.driver_id":
            p.value = "nan_probe"
    onnx.checker.check_model(m)
    return m


def persona(driver_id, gain, response_per_m, accel_mps2, decel_mps2, note):
    """v_t = (1 − r)·v_{t−1} + r·gain·v_track_t from the current speed (an RNN
    with ReLU, exact for v ≥ 0), capped by what the persona's acceleration a
    and braking b allow: sqrt(v0² + 2·a·s) from the window start,
    sqrt(2·a·d_prev) after a stop and sqrt(2·b·d_next) before one."""
    road = ["v_track_mps", "dist_next_stop_m", "dist_prev_stop_m"]
    nodes = [
        helper.make_node("Slice", ["past", "s_start", "s_end", "s_axes"], ["v0"]),          # (N,1,1)
        helper.make_node("Transpose", ["v0"], ["h0"], perm=[1, 0, 2]),                     # (1,N,1)
        helper.make_node("Slice", ["future", "c0", "c1", "ax2"], ["vt"]),                 # (N,100,1)
        helper.make_node("Transpose", ["vt"], ["x"], perm=[1, 0, 2]),                     # (100,N,1)
        helper.make_node("RNN", ["x", "W", "R", "B", "", "h0"], ["y"], hidden_size=1, activations=["Relu"]),
        helper.make_node("Squeeze", ["y", "ax1"], ["ys"]),                                 # (100,N,1)
        helper.make_node("Transpose", ["ys"], ["v_follow"], perm=[1, 0, 2]),             # (N,100,1)
        # braking for the next stop
        helper.make_node("Slice", ["future", "c1", "c2", "ax2"], ["dn"]),
        helper.make_node("Relu", ["dn"], ["dn_pos"]),
        helper.make_node("Mul", ["dn_pos", "two_b"], ["dn2b"]),
        helper.make_node("Sqrt", ["dn2b"], ["v_brake"]),
        # pulling away from the previous stop
        helper.make_node("Slice", ["future", "c2", "c3", "ax2"], ["dp"]),
        helper.make_node("Relu", ["dp"], ["dp_pos"]),
        helper.make_node("Mul", ["dp_pos", "two_a"], ["dp2a"]),
        helper.make_node("Sqrt", ["dp2a"], ["v_pull"]),
        # accelerating from the current speed
        helper.make_node("Mul", ["v0", "v0"], ["v0sq"]),
        helper.make_node("Add", ["v0sq", "two_a_s"], ["vacc2"]),
        helper.make_node("Sqrt", ["vacc2"], ["v_acc"]),
        helper.make_node("Min", ["v_follow", "v_brake", "v_pull", "v_acc"], ["speed"]),
    ]
    s_m = np.arange(1, FUTURE + 1, dtype=np.float32).reshape(1, FUTURE, 1)
    inits = {
        "s_start": np.array([PAST, 0], np.int64), "s_end": np.array([PAST + 1, 1], np.int64),
        "s_axes": np.array([1, 2], np.int64),
        "c0": np.array([0], np.int64), "c1": np.array([1], np.int64), "c2": np.array([2], np.int64),
        "c3": np.array([3], np.int64),
        "ax1": np.array([1], np.int64), "ax2": np.array([2], np.int64),
        "W": np.array([[[response_per_m * gain]]], np.float32),
        "R": np.array([[[1.0 - response_per_m]]], np.float32),
        "B": np.zeros((1, 2), np.float32),
        "two_b": np.array(2.0 * decel_mps2, np.float32),
        "two_a": np.array(2.0 * accel_mps2, np.float32),
        "two_a_s": (2.0 * accel_mps2 * s_m).astype(np.float32),
    }
    meta = {
        "bev_batch.driver_id": driver_id,
        "bev_batch.kind": "analytic",
        "bev_batch.training": json.dumps({
            "kind": "analytic persona (not learned)", "gain": gain, "response_per_m": response_per_m,
            "accel_mps2": accel_mps2, "decel_mps2": decel_mps2, "note": note}),
    }
    # Raw units in and out: identity scalers keep the arithmetic readable.
    return model(nodes, inits, road, identity_scaler(road), meta, driver_id)


def lstm(nodes, inits, name, x, n_in, hidden, bidir, initial_h=None, rng=None):
    dirs = 2 if bidir else 1
    k = 1.0 / np.sqrt(hidden)
    inits[f"{name}_W"] = rng.uniform(-k, k, (dirs, 4 * hidden, n_in)).astype(np.float32)
    inits[f"{name}_R"] = rng.uniform(-k, k, (dirs, 4 * hidden, hidden)).astype(np.float32)
    inits[f"{name}_B"] = rng.uniform(-k, k, (dirs, 8 * hidden)).astype(np.float32)
    ins = [x, f"{name}_W", f"{name}_R", f"{name}_B"]
    if initial_h:
        ins += ["", initial_h]
    nodes.append(helper.make_node(
        "LSTM", ins, [f"{name}_Y", f"{name}_Yh"], hidden_size=hidden,
        direction="bidirectional" if bidir else "forward"))
    # Multiply-adds per step: 4 gates × (input + recurrent) per direction.
    return 2 * dirs * 4 * hidden * (n_in + hidden)


def paper_arch(seed=7, road=PAPER_ROAD):
    """Two BiLSTM encoders (32), fusion dense 2·u_e = 64 (dropout 0.25 is
    identity at inference), LSTM decoder 64 started from h^D and fed the future
    road features, BiLSTM 64, time-distributed dense."""
    rng = np.random.default_rng(seed)
    n_r = len(road)
    nodes, inits = [], {}
    flops = 0
    nodes.append(helper.make_node("Transpose", ["past"], ["past_t"], perm=[1, 0, 2]))
    nodes.append(helper.make_node("Transpose", ["future"], ["fut_t"], perm=[1, 0, 2]))
    flops += (PAST + 1) * lstm(nodes, inits, "enc_p", "past_t", 2 + n_r, 32, True, rng=rng)
    flops += FUTURE * lstm(nodes, inits, "enc_f", "fut_t", n_r, 32, True, rng=rng)
    inits["flat"] = np.array([0, -1], np.int64)
    for e in ("enc_p", "enc_f"):
        nodes.append(helper.make_node("Transpose", [f"{e}_Yh"], [f"{e}_hb"], perm=[1, 0, 2]))  # (N,2,32)
        nodes.append(helper.make_node("Reshape", [f"{e}_hb", "flat"], [f"{e}_h"]))            # (N,64)
    nodes.append(helper.make_node("Concat", ["enc_p_h", "enc_f_h"], ["fused_in"], axis=1))     # (N,128)
    inits["fuse_W"] = (rng.standard_normal((128, 64)) / np.sqrt(128)).astype(np.float32)
    inits["fuse_b"] = np.zeros(64, np.float32)
    nodes.append(helper.make_node("Gemm", ["fused_in", "fuse_W", "fuse_b"], ["fused_lin"]))
    nodes.append(helper.make_node("Tanh", ["fused_lin"], ["h_d"]))                             # (N,64)
    flops += 2 * 128 * 64
    inits["ax0"] = np.array([0], np.int64)
    inits["ax1"] = np.array([1], np.int64)
    nodes.append(helper.make_node("Unsqueeze", ["h_d", "ax0"], ["h_d0"]))                      # (1,N,64)
    flops += FUTURE * lstm(nodes, inits, "dec", "fut_t", n_r, 64, False, initial_h="h_d0", rng=rng)
    nodes.append(helper.make_node("Squeeze", ["dec_Y", "ax1"], ["dec_seq"]))                   # (100,N,64)
    flops += FUTURE * lstm(nodes, inits, "post", "dec_seq", 64, 64, True, rng=rng)
    nodes.append(helper.make_node("Transpose", ["post_Y"], ["post_b"], perm=[2, 0, 1, 3]))    # (N,100,2,64)
    inits["seq_flat"] = np.array([0, 0, -1], np.int64)
    nodes.append(helper.make_node("Reshape", ["post_b", "seq_flat"], ["post_seq"]))            # (N,100,128)
    inits["td_W"] = (rng.standard_normal((128, 1)) / np.sqrt(128)).astype(np.float32)
    inits["td_b"] = np.zeros(1, np.float32)
    nodes.append(helper.make_node("MatMul", ["post_seq", "td_W"], ["td"]))
    nodes.append(helper.make_node("Add", ["td", "td_b"], ["speed"]))
    flops += FUTURE * 2 * 128
    scaler = {"v_mps": [9.0, 5.0], "a_mps2": [0.0, 0.8]}
    for f in road:
        if f not in CATEGORICAL:
            scaler[f] = {"speed_limit_kph": [40.0, 12.0], "edge_speed_kph": [35.0, 12.0], "curvature": [2.0, 3.0],
                         "grade": [0.0, 0.03], "heading_change_deg": [10.0, 25.0],
                         "dist_next_stop_m": [150.0, 120.0], "dist_prev_stop_m": [150.0, 120.0]}.get(f, [0.0, 1.0])
    meta = {
        "bev_batch.driver_id": "paper_arch_random",
        "bev_batch.kind": "untrained (seeded random weights): architecture and throughput tests only",
        "bev_batch.flops_per_window": str(flops),
    }
    return model(nodes, inits, road, scaler, meta, "paper_arch")


def sgemm(n=1024):
    g = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])], "sgemm",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n]),
         helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n])],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    return m


def bad_models():
    out = {}
    m = hold_last()
    del m.metadata_props[:]
    out["bad_no_metadata"] = m
    m = hold_last()
    for p in m.metadata_props:
        if p.key == "bev_batch.road_features":
            p.value = "v_track_mps,warp_factor"
    out["bad_unknown_feature"] = m
    m = hold_last()
    for p in m.metadata_props:
        if p.key == "bev_batch.scaler":
            p.value = json.dumps({"v_mps": [8.0, 4.0], "a_mps2": [0.0, 1.0], "v_track_mps": [10.0, 0.0]})
    out["bad_scaler"] = m
    # `past` with 41 steps while the metadata says 50 m (51 points).
    road = ["v_track_mps", "grade"]
    nodes = [helper.make_node("Slice", ["future", "c0", "c1", "ax2"], ["speed"])]
    inits = {"c0": np.array([0], np.int64), "c1": np.array([1], np.int64), "ax2": np.array([2], np.int64)}
    out["bad_past_shape"] = model(nodes, inits, road, identity_scaler(road),
                                  {"bev_batch.driver_id": "bad"}, "bad", past_steps=41)
    return out


def with_props(m, **changes):
    """`m` with metadata keys (without the `bev_batch.` prefix) replaced or, for None, removed."""
    keep = []
    for p in m.metadata_props:
        k = p.key.removeprefix("bev_batch.")
        if k in changes:
            if changes[k] is not None:
                keep.append((p.key, changes[k]))
        else:
            keep.append((p.key, p.value))
    del m.metadata_props[:]
    for k, v in keep:
        e = m.metadata_props.add()
        e.key, e.value = k, v
    return m


def bad_input_models():
    """The corpus: name → bytes."""
    road = ["v_track_mps", "grade"]
    out = {}
    out["01_empty"] = b""
    out["02_text"] = b"this is not an ONNX model\n"
    out["03_truncated"] = hold_last().SerializeToString()[:300]
    out["04_no_metadata"] = bad_models()["bad_no_metadata"].SerializeToString()
    out["05_wrong_contract"] = with_props(hold_last(), contract="driver-v9").SerializeToString()
    out["06_unknown_feature"] = bad_models()["bad_unknown_feature"].SerializeToString()
    out["07_zero_std_scaler"] = bad_models()["bad_scaler"].SerializeToString()
    out["08_past_steps"] = bad_models()["bad_past_shape"].SerializeToString()
    out["09_missing_road_features"] = with_props(hold_last(), road_features=None).SerializeToString()
    out["10_past_m_not_a_number"] = with_props(hold_last(), past_m="fifty").SerializeToString()
    out["11_scaler_not_json"] = with_props(hold_last(), scaler="{v_mps: [8, 4]").SerializeToString()
    out["12_categorical_scaled"] = with_props(
        hold_last(), road_features="v_track_mps,traffic_signal",
        scaler=json.dumps({"v_mps": [8.0, 4.0], "a_mps2": [0.0, 1.0], "v_track_mps": [10.0, 5.0],
                           "traffic_signal": [0.1, 0.3]})).SerializeToString()
    # Graph-level violations: build on a model whose output is a Slice of `future`.
    nodes = [helper.make_node("Slice", ["future", "c0", "c1", "ax2"], ["speed"])]
    inits = {"c0": np.array([0], np.int64), "c1": np.array([1], np.int64), "ax2": np.array([2], np.int64)}
    meta = {"bev_batch.driver_id": "bad"}
    out["13_future_steps"] = model(nodes, inits, road, identity_scaler(road), meta, "bad", fut_steps=60,
                                   out_shape=["N", 60, 1]).SerializeToString()
    out["14_output_steps"] = model(
        [helper.make_node("Slice", ["future", "c0", "c1", "ax2"], ["s0"]),
         helper.make_node("Slice", ["s0", "t0", "t1", "ax1"], ["speed"])],
        dict(inits, t0=np.array([0], np.int64), t1=np.array([50], np.int64), ax1=np.array([1], np.int64)),
        road, identity_scaler(road), meta, "bad", out_shape=["N", 50, 1]).SerializeToString()
    m = model(nodes, inits, road, identity_scaler(road), meta, "bad")
    m.graph.input[0].name = "history"
    m.graph.node[0].input[0] = "future"
    out["15_input_names"] = m.SerializeToString()
    m = model(nodes, inits, road, identity_scaler(road), meta, "bad")
    for d in list(m.graph.input) + list(m.graph.output):
        d.type.tensor_type.shape.dim[0].ClearField("dim_param")
        d.type.tensor_type.shape.dim[0].dim_value = 1
    out["16_static_batch"] = m.SerializeToString()
    m = model([helper.make_node("Slice", ["future", "c0", "c1", "ax2"], ["s64"]),
               helper.make_node("Cast", ["s64"], ["speed"], to=TensorProto.FLOAT)],
              inits, road, identity_scaler(road), meta, "bad")
    m.graph.input[1].type.tensor_type.elem_type = TensorProto.DOUBLE
    out["17_double_inputs"] = m.SerializeToString()
    # Valid shapes, but the graph fails when run: a Reshape to a size that
    # does not divide the input.
    out["18_fails_when_run"] = model(
        [helper.make_node("Reshape", ["future", "shape7"], ["r"]),
         helper.make_node("Slice", ["r", "z0", "z1", "zax"], ["speed"])],
        {"shape7": np.array([-1, 7, 1], np.int64), "z0": np.array([0], np.int64),
         "z1": np.array([100], np.int64), "zax": np.array([1], np.int64)},
        road, identity_scaler(road), meta, "bad").SerializeToString()
    return out


def save(m, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    onnx.save(m, path)
    print(f"wrote {os.path.relpath(path, ROOT)} ({os.path.getsize(path)} bytes)")


def main():
    fx = os.path.join(ROOT, "tests", "fixtures", "models")
    save(persona("calm", 0.92, 0.1, 1.0, 1.2,
                 "8 % under the tracked speed, adapts over ~10 m, accelerates at 1.0 and brakes at 1.2 m/s²"),
         os.path.join(ROOT, "models", "calm.onnx"))
    save(persona("brisk", 1.04, 0.15, 2.2, 2.8,
                 "4 % over the tracked speed, adapts over ~7 m, accelerates at 2.2 and brakes late at 2.8 m/s²"),
         os.path.join(ROOT, "models", "brisk.onnx"))
    save(persona("normal", 0.98, 0.12, 1.5, 2.0,
                 "2 % under the tracked speed, adapts over ~8 m, accelerates at 1.5 and brakes at 2.0 m/s²"),
         os.path.join(ROOT, "models", "normal.onnx"))
    save(hold_last(), os.path.join(fx, "hold_last.onnx"))
    save(nan_probe(), os.path.join(fx, "nan_probe.onnx"))
    save(paper_arch(), os.path.join(fx, "paper_arch.onnx"))
    save(sgemm(), os.path.join(fx, "sgemm_1024.onnx"))
    for name, m in bad_models().items():
        save(m, os.path.join(fx, f"{name}.onnx"))
    corpus = os.path.join(ROOT, "tests", "bad_inputs", "models")
    os.makedirs(corpus, exist_ok=True)
    for name, data in bad_input_models().items():
        path = os.path.join(corpus, f"{name}.onnx")
        with open(path, "wb") as f:
            f.write(data)
        print(f"wrote {os.path.relpath(path, ROOT)} ({len(data)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

mod common;

use ardup_gpu::error::Error;
use ardup_gpu::gpu::{Gpu, GpuOptions};
use ardup_gpu::graph::{run_op, Graph};
use ardup_gpu::ops::elementwise::{Binary, BinaryKind, Unary, UnaryKind};
use ardup_gpu::tensor::{DType, HostTensor, Tensor, TensorDesc};
use common::{assert_close, gpu};

/// x -> silu -> (+ b broadcast) -> * x -> gelu, with a reshape view in the middle.
fn chain(g: &mut Graph, b: Tensor) -> ardup_gpu::Result<()> {
    let x = g.input("x", TensorDesc::f32([4, 3, 5]));
    let b = g.constant("b", b);
    let s = g.op("silu", Unary(UnaryKind::Silu), &[x])?;
    let v = g.reshape(s, [4, 15])?;
    let v = g.reshape(v, [4, 3, 5])?;
    let a = g.op("add_b", Binary(BinaryKind::Add), &[v, b])?;
    let m = g.op("mul_x", Binary(BinaryKind::Mul), &[a, x])?;
    let y = g.op("gelu", Unary(UnaryKind::GeluErf), &[m])?;
    g.output("y", y);
    g.output("silu", s);
    Ok(())
}

#[test]
fn recorded_graph_matches_op_by_op_and_cpu() {
    let g0 = gpu();
    let xh = HostTensor::random([4, 3, 5], 7, 2.0);
    let bh = HostTensor::random([3, 1], 8, 1.0);
    let b = Tensor::upload(g0, &bh, DType::F32).unwrap();
    let mut g = Graph::new();
    chain(&mut g, b.clone()).unwrap();
    let want = g.run_cpu(g0, &[("x", &xh)]).unwrap();
    let exec = g.clone().compile(g0).unwrap();
    assert_eq!(exec.dispatch_count(), 4);
    exec.set_input(g0, "x", &xh).unwrap();
    exec.run(g0).unwrap();
    let got = exec.download_outputs(g0).unwrap();

    // Op by op through the eager path.
    let x = Tensor::upload(g0, &xh, DType::F32).unwrap();
    let s = &run_op(g0, Unary(UnaryKind::Silu), &[&x]).unwrap()[0];
    let a = &run_op(g0, Binary(BinaryKind::Add), &[s, &b]).unwrap()[0];
    let m = &run_op(g0, Binary(BinaryKind::Mul), &[a, &x]).unwrap()[0];
    let y = run_op(g0, Unary(UnaryKind::GeluErf), &[m]).unwrap()[0]
        .download(g0)
        .unwrap();

    let by_name =
        |v: &[(String, HostTensor)], n: &str| v.iter().find(|(k, _)| k == n).unwrap().1.clone();
    assert_eq!(
        by_name(&got, "y").data,
        y.data,
        "recorded vs op-by-op must be bit-identical"
    );
    assert_close(
        &by_name(&got, "y"),
        &by_name(&want, "y"),
        1e-5,
        1e-5,
        "graph vs cpu",
    );
    assert_close(
        &by_name(&got, "silu"),
        &by_name(&want, "silu"),
        1e-6,
        1e-6,
        "silu output",
    );

    // Running again with the same input gives the same bits.
    exec.run(g0).unwrap();
    assert_eq!(exec.download_outputs(g0).unwrap(), got);
}

#[test]
fn memory_plan_reuses_buffers_in_a_long_chain() {
    let g0 = gpu();
    let mut g = Graph::new();
    let mut x = g.input("x", TensorDesc::f32([1024]));
    for i in 0..20 {
        x = g
            .op(&format!("silu{i}"), Unary(UnaryKind::Silu), &[x])
            .unwrap();
    }
    g.output("y", x);
    let exec = g.compile(g0).unwrap();
    let m = exec.memory();
    assert_eq!(m.unplanned_bytes, 20 * 4096);
    assert_eq!(
        m.planned_bytes,
        2 * 4096,
        "a chain needs two ping-pong buffers: {m:?}"
    );
    assert_eq!(m.buffers, 2);
    let xh = HostTensor::random([1024], 3, 3.0);
    exec.set_input(g0, "x", &xh).unwrap();
    exec.run(g0).unwrap();
    let got = exec.output("y").unwrap().download(g0).unwrap();
    let mut want = xh.clone();
    for _ in 0..20 {
        want.data
            .iter_mut()
            .for_each(|v| *v = UnaryKind::Silu.apply(*v));
    }
    assert_close(&got, &want, 1e-6, 1e-5, "20 silus");
}

#[test]
fn debug_mode_names_first_node_producing_non_finite_values() {
    let g0 = gpu();
    let mut g = Graph::new();
    let x = g.input("x", TensorDesc::f32([8]));
    let z = g.input("zero", TensorDesc::f32([8]));
    let a = g.op("fine", Unary(UnaryKind::Silu), &[x]).unwrap();
    let d = g
        .op("divide_by_zero", Binary(BinaryKind::Div), &[a, z])
        .unwrap();
    let e = g.op("after", Unary(UnaryKind::Silu), &[d]).unwrap();
    g.output("e", e);
    let exec = g.compile(g0).unwrap();
    exec.set_input(g0, "x", &HostTensor::from_fn([8], |i| i as f32 - 3.5))
        .unwrap();
    exec.set_input(g0, "zero", &HostTensor::zeros([8])).unwrap();
    match exec.run_debug(g0) {
        Err(Error::NonFinite { node, .. }) => assert_eq!(node, "divide_by_zero"),
        other => panic!("expected NonFinite, got {other:?}"),
    }
}

#[test]
fn tensor_over_binding_limit_is_a_clear_error() {
    let g0 = gpu();
    let limit = g0.limits.max_storage_buffer_binding_size as usize;
    let n = limit / 4 + 1024;
    if (n * 4) as u64 > g0.limits.max_buffer_size {
        return; // this adapter cannot even allocate it; nothing to check
    }
    let mut g = Graph::new();
    let x = g.input("big", TensorDesc::f32([n]));
    let y = g.op("silu", Unary(UnaryKind::Silu), &[x]).unwrap();
    g.output("y", y);
    let err = g.compile(g0).err().expect("over the binding limit");
    let msg = err.to_string();
    assert!(
        msg.contains("max_storage_buffer_binding_size") && msg.contains("silu"),
        "{msg}"
    );
}

#[test]
fn shape_errors_name_the_node() {
    let mut g = Graph::new();
    let a = g.input("a", TensorDesc::f32([2, 3]));
    let b = g.input("b", TensorDesc::f32([4]));
    let err = g
        .op("bad_add", Binary(BinaryKind::Add), &[a, b])
        .unwrap_err();
    assert!(err.to_string().contains("bad_add"), "{err}");
}

#[test]
fn unknown_adapter_lists_the_adapters_found() {
    let err = Gpu::new(&GpuOptions {
        adapter: Some("no-such-gpu-xyz".into()),
        ..Default::default()
    })
    .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("no-such-gpu-xyz") && msg.contains("adapters found"),
        "{msg}"
    );
}

#[test]
fn profiler_times_every_dispatch() {
    let g0 = gpu();
    if !g0.supports_timestamps() {
        return;
    }
    let mut g = Graph::new();
    let x = g.input("x", TensorDesc::f32([4096]));
    let a = g.op("s1", Unary(UnaryKind::Silu), &[x]).unwrap();
    let b = g.op("s2", Binary(BinaryKind::Add), &[a, x]).unwrap();
    g.output("b", b);
    let exec = g.compile(g0).unwrap();
    let report = exec.profile(g0).unwrap();
    assert_eq!(report.dispatches.len(), 2);
    assert_eq!(report.rows.len(), 2);
    assert!(report.total_ns() > 0.0);
    assert!(report.to_string().contains("unary"));
}

#[test]
fn cpu_oracle_keeps_index_dtypes() {
    use ardup_gpu::ops::tensor::EmbeddingGather;
    let g0 = gpu();
    let table = HostTensor::random([11, 5], 4, 1.0);
    let ids = HostTensor::new([2, 3], vec![0.0, 3.0, 10.0, 1.0, 1.0, 7.0]).unwrap();
    let mut g = Graph::new();
    let i = g.input("ids", TensorDesc::new([2, 3], DType::U32));
    let t = g.constant("table", Tensor::upload(g0, &table, DType::F32).unwrap());
    let e = g.op("gather", EmbeddingGather, &[i, t]).unwrap();
    g.output("e", e);
    let want = g.run_cpu(g0, &[("ids", &ids)]).unwrap();
    let exec = g.compile(g0).unwrap();
    exec.set_input(g0, "ids", &ids).unwrap();
    exec.run(g0).unwrap();
    let got = exec.output("e").unwrap().download(g0).unwrap();
    assert_eq!(got, want[0].1);
    assert_eq!(&got.data[10..15], &table.data[50..55], "id 10 picks row 10");
}

/// An op's setup dispatches (here the Winograd weight transform) run once when the executable
/// is built where the inputs they read are constants, and on every run where they are graph
/// inputs; either way every run computes with the current inputs.
#[test]
fn setup_dispatches_run_once_on_constants_and_every_run_on_inputs() {
    use ardup_gpu::ops::conv::{Conv2d, ConvTile, Padding};
    use ardup_gpu::ops::Op;
    let g = gpu();
    let mut conv = Conv2d::new(1, Padding::Pad(1));
    conv.tile = Some(ConvTile::Winograd);
    let w = HostTensor::random([8, 8, 3, 3], 7, 1.0);
    let xs = [
        HostTensor::random([1, 8, 9, 9], 8, 1.0),
        HostTensor::random([1, 8, 9, 9], 9, 1.0),
    ];
    let build = |weight_is_constant: bool| {
        let mut gr = Graph::new();
        let x = gr.input("x", TensorDesc::f32([1, 8, 9, 9]));
        let wv = if weight_is_constant {
            gr.constant("w", Tensor::upload(g, &w, DType::F32).unwrap())
        } else {
            gr.input("w", TensorDesc::f32([8, 8, 3, 3]))
        };
        let y = gr.op("conv", conv, &[x, wv]).unwrap();
        gr.output("y", y);
        gr.compile(g).unwrap()
    };
    let (fixed, fed) = (build(true), build(false));
    // Input transform, GEMM, output transform per run; the weight transform only when fed.
    assert_eq!(fixed.dispatch_count(), 3);
    assert_eq!(fed.dispatch_count(), 4);
    assert!(fixed.memory().persistent_bytes >= 36 * 8 * 8 * 4);
    fed.set_input(g, "w", &w).unwrap();
    for x in &xs {
        let want = conv.cpu(&[x, &w]).unwrap().remove(0);
        for exec in [&fixed, &fed] {
            exec.set_input(g, "x", x).unwrap();
            exec.run(g).unwrap();
            let got = exec.output("y").unwrap().download(g).unwrap();
            assert_close(&got, &want, 2e-3, 1e-5, "winograd conv in a graph");
        }
    }
}

use std::sync::Arc;

use super::builder::{Graph, Source};
use super::plan::{self, Interval};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, PipelineKey, ProfileReport};
use crate::ops::{Cost, KernelPlan, Slot};
use crate::tensor::{HostTensor, Tensor, TensorDesc};

use crate::gpu::CompiledPipeline;

/// Bytes the executable holds, by kind.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct MemoryReport {
    /// Shared intermediate buffers after liveness planning (what is allocated).
    pub planned_bytes: u64,
    /// What the intermediates would take with one buffer each.
    pub unplanned_bytes: u64,
    /// The most intermediate bytes live at one node (the bound a plan can reach).
    pub peak_live_bytes: u64,
    pub input_bytes: u64,
    pub constant_bytes: u64,
    /// Buffers ops keep across runs (`KernelPlan::persistent`).
    pub persistent_bytes: u64,
    pub uniform_bytes: u64,
    pub buffers: usize,
}

impl MemoryReport {
    /// Peak device memory of a run: planned intermediates + inputs + constants + persistent
    /// buffers + uniforms.
    pub fn peak_bytes(&self) -> u64 {
        self.planned_bytes
            + self.input_bytes
            + self.constant_bytes
            + self.persistent_bytes
            + self.uniform_bytes
    }
}

struct Step {
    pipeline: Arc<CompiledPipeline>,
    bind_group: wgpu::BindGroup,
    uniform_offset: u32,
    workgroups: [u32; 3],
    node: usize,
    label: String,
    cost: Cost,
}

struct NodeInfo {
    name: String,
    op: &'static str,
    outputs: Vec<Tensor>,
    steps: std::ops::Range<usize>,
}

/// A compiled graph: pipelines, buffers and bind groups are made once; `run` records every
/// dispatch into one compute pass and submits once.
pub struct Executable {
    steps: Vec<Step>,
    nodes: Vec<NodeInfo>,
    inputs: Vec<(String, Tensor)>,
    outputs: Vec<(String, Tensor)>,
    memory: MemoryReport,
    adapter: String,
    _uniforms: wgpu::Buffer,
}

fn record_steps(steps: &[Step], pass: &mut wgpu::ComputePass<'_>) {
    for s in steps {
        pass.set_pipeline(&s.pipeline.pipeline);
        pass.set_bind_group(0, &s.bind_group, &[s.uniform_offset]);
        pass.dispatch_workgroups(s.workgroups[0], s.workgroups[1], s.workgroups[2]);
    }
}

fn align(x: u64, a: u64) -> u64 {
    x.div_ceil(a.max(1)) * a.max(1)
}

impl Executable {
    pub(crate) fn compile(graph: Graph, gpu: &Gpu) -> Result<Executable> {
        let n_nodes = graph.nodes.len();
        let end = n_nodes; // outputs stay live past the last node

        // Liveness of each root value produced by a node.
        let mut last_use: Vec<Option<usize>> = vec![None; graph.values.len()];
        for (ni, node) in graph.nodes.iter().enumerate() {
            for v in &node.inputs {
                let r = graph.root(*v).0;
                last_use[r] = Some(last_use[r].map_or(ni, |l: usize| l.max(ni)));
            }
        }
        for (_, v) in &graph.outputs {
            last_use[graph.root(*v).0] = Some(end);
        }

        // Plan each node's kernels first: scratch sizes join the memory plan.
        let mut plans: Vec<KernelPlan> = Vec::with_capacity(n_nodes);
        for node in &graph.nodes {
            let ins: Vec<TensorDesc> = node
                .inputs
                .iter()
                .map(|v| graph.values[v.0].desc.clone())
                .collect();
            let outs: Vec<TensorDesc> = node
                .outputs
                .iter()
                .map(|v| graph.values[v.0].desc.clone())
                .collect();
            let p = node.op.plan(gpu, &ins, &outs).map_err(|e| match e {
                Error::Shape { op, message } => Error::Shape {
                    op: format!("{op} (node `{}`)", node.name),
                    message,
                },
                other => other,
            })?;
            plans.push(p);
        }

        // Setup dispatches that read only constants run once, here; others on every run.
        let is_constant = |v: &super::ValueId| {
            matches!(graph.values[graph.root(*v).0].source, Source::Constant(_))
        };
        for (node, p) in graph.nodes.iter().zip(plans.iter_mut()) {
            let reads_constants_only =
                p.setup
                    .iter()
                    .flat_map(|d| &d.bindings)
                    .all(|b| match b.slot {
                        Slot::Input(i) => node.inputs.get(i).is_some_and(is_constant),
                        _ => true,
                    });
            if !reads_constants_only {
                let mut every_run = std::mem::take(&mut p.setup);
                every_run.append(&mut p.dispatches);
                p.dispatches = every_run;
            }
        }
        let mut persistent_bytes = 0u64;
        let persistent: Vec<Vec<(Arc<wgpu::Buffer>, u64)>> = plans
            .iter()
            .zip(&graph.nodes)
            .map(|(p, node)| {
                p.persistent
                    .iter()
                    .map(|&b| {
                        let bytes = align(b.max(16), 16);
                        gpu.check_buffer_size(
                            &format!("node `{}` persistent buffer", node.name),
                            bytes,
                        )?;
                        persistent_bytes += bytes;
                        Ok((
                            Arc::new(gpu.create_storage_buffer(bytes, "persistent")),
                            bytes,
                        ))
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<_>>()?;

        // Memory requests: node outputs (root values) and per-node scratch.
        let mut requests: Vec<Interval> = Vec::new();
        let mut request_of_value: Vec<Option<usize>> = vec![None; graph.values.len()];
        for (vi, v) in graph.values.iter().enumerate() {
            if let Source::Node { node, .. } = v.source {
                let bytes = v.desc.buffer_bytes();
                gpu.check_buffer_size(&format!("`{}` {}", v.name, v.desc), bytes)?;
                request_of_value[vi] = Some(requests.len());
                requests.push(Interval {
                    first: node,
                    last: last_use[vi].unwrap_or(node).max(node),
                    bytes,
                });
            }
        }
        let mut scratch_requests: Vec<Vec<usize>> = Vec::with_capacity(n_nodes);
        for (ni, p) in plans.iter().enumerate() {
            let mut ids = Vec::new();
            for &bytes in &p.scratch {
                ids.push(requests.len());
                requests.push(Interval {
                    first: ni,
                    last: ni,
                    bytes: align(bytes.max(16), 16),
                });
            }
            scratch_requests.push(ids);
        }
        let mplan = plan::greedy_by_size(&requests);
        let objects: Vec<Arc<wgpu::Buffer>> = mplan
            .objects
            .iter()
            .map(|&b| Arc::new(gpu.create_storage_buffer(b, "intermediate")))
            .collect();

        // Tensors for every value.
        let mut tensors: Vec<Option<Tensor>> = vec![None; graph.values.len()];
        let mut inputs = Vec::new();
        let mut memory = MemoryReport {
            planned_bytes: mplan.total_bytes(),
            unplanned_bytes: requests.iter().map(|r| r.bytes).sum(),
            peak_live_bytes: plan::peak_live_bytes(&requests),
            buffers: objects.len(),
            persistent_bytes,
            ..Default::default()
        };
        for (vi, v) in graph.values.iter().enumerate() {
            let t = match &v.source {
                Source::Input => {
                    let t = Tensor::zeros(gpu, v.desc.clone())?;
                    memory.input_bytes += v.desc.buffer_bytes();
                    inputs.push((v.name.clone(), t.clone()));
                    t
                }
                Source::Constant(t) => {
                    memory.constant_bytes += t.desc.bytes();
                    t.clone()
                }
                Source::Node { .. } => {
                    let o = mplan.assignment[request_of_value[vi].expect("node value requested")];
                    Tensor::from_buffer(objects[o].clone(), 0, v.desc.clone())
                }
                Source::View(base) => {
                    let b = tensors[base.0].as_ref().expect("views follow their base");
                    Tensor::from_buffer(b.buffer.clone(), b.offset, v.desc.clone())
                }
            };
            tensors[vi] = Some(t);
        }
        let tensor = |v: super::ValueId| tensors[v.0].clone().expect("all values resolved");

        // Uniform arena: one slot per dispatch, bound with a dynamic offset.
        let max_params = plans
            .iter()
            .flat_map(|p| {
                p.setup
                    .iter()
                    .chain(&p.dispatches)
                    .map(|d| d.params.len() as u64)
            })
            .max()
            .unwrap_or(0);
        let slot = align(max_params.max(16), 16);
        if slot > gpu.limits.max_uniform_buffer_binding_size {
            return Err(Error::Graph(format!(
                "a parameter block of {slot} bytes exceeds max_uniform_buffer_binding_size"
            )));
        }
        let stride = align(slot, gpu.limits.min_uniform_buffer_offset_alignment as u64);
        let n_dispatches: usize = plans
            .iter()
            .map(|p| p.setup.len() + p.dispatches.len())
            .sum();
        let mut arena = vec![0u8; (stride * n_dispatches.max(1) as u64) as usize];
        let uniforms = {
            let mut k = 0usize;
            for p in &plans {
                for d in p.setup.iter().chain(&p.dispatches) {
                    let at = k * stride as usize;
                    arena[at..at + d.params.len()].copy_from_slice(&d.params);
                    k += 1;
                }
            }
            use wgpu::util::DeviceExt;
            gpu.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("uniform arena"),
                    contents: &arena,
                    usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                })
        };
        memory.uniform_bytes = arena.len() as u64;

        let max_wg = gpu.limits.max_compute_workgroups_per_dimension;
        let max_bindings = gpu.limits.max_storage_buffers_per_shader_stage as usize;
        let storage_align = gpu.limits.min_storage_buffer_offset_alignment as u64;
        let mut steps = Vec::with_capacity(n_dispatches);
        let mut setup_steps = Vec::new();
        let mut arena_slot = 0u64;
        let mut nodes = Vec::with_capacity(n_nodes);
        for (ni, (node, p)) in graph.nodes.iter().zip(plans).enumerate() {
            let ins: Vec<TensorDesc> = node
                .inputs
                .iter()
                .map(|v| graph.values[v.0].desc.clone())
                .collect();
            let outs: Vec<TensorDesc> = node
                .outputs
                .iter()
                .map(|v| graph.values[v.0].desc.clone())
                .collect();
            let node_cost = node.op.cost(&ins, &outs);
            let share = 1.0 / p.dispatches.len().max(1) as f64;
            let first_step = steps.len();
            let once = p.setup.iter().map(|d| (d, true));
            for (d, is_setup) in once.chain(p.dispatches.iter().map(|d| (d, false))) {
                let ctx = |what: &str| format!("node `{}` ({}) {what}", node.name, node.op.name());
                if d.workgroups.iter().any(|&w| w > max_wg) {
                    return Err(Error::DispatchLimit {
                        op: ctx(d.entry),
                        workgroups: d.workgroups,
                        limit: max_wg,
                    });
                }
                d.check_bindings().map_err(|m| Error::Graph(ctx(&m)))?;
                if d.bindings.len() > max_bindings {
                    return Err(Error::Graph(ctx(&format!(
                        "uses {} storage bindings; the adapter allows {max_bindings}",
                        d.bindings.len()
                    ))));
                }
                let mut resources: Vec<(Arc<wgpu::Buffer>, u64, u64)> = Vec::new();
                for b in &d.bindings {
                    let (t, what) = match b.slot {
                        Slot::Input(i) => {
                            (node.inputs.get(i).map(|v| tensor(*v)), format!("input {i}"))
                        }
                        Slot::Output(i) => (
                            node.outputs.get(i).map(|v| tensor(*v)),
                            format!("output {i}"),
                        ),
                        Slot::Scratch(i) => (
                            scratch_requests[ni].get(i).map(|&r| {
                                let o = mplan.assignment[r];
                                Tensor::from_buffer(
                                    objects[o].clone(),
                                    0,
                                    TensorDesc::f32([requests[r].bytes as usize / 4]),
                                )
                            }),
                            format!("scratch {i}"),
                        ),
                        Slot::Persistent(i) => (
                            persistent[ni].get(i).map(|(b, bytes)| {
                                Tensor::from_buffer(
                                    b.clone(),
                                    0,
                                    TensorDesc::f32([*bytes as usize / 4]),
                                )
                            }),
                            format!("persistent {i}"),
                        ),
                    };
                    let t = t.ok_or_else(|| Error::Graph(ctx(&format!("binds missing {what}"))))?;
                    let avail = t.buffer.size() - t.offset;
                    let (off, size) = match b.range {
                        Some((o, s)) => (o, s),
                        None => (0, align(t.desc.bytes().max(4), 16).min(avail)),
                    };
                    if off + size > avail {
                        return Err(Error::Graph(ctx(&format!(
                            "binds bytes {off}..{} of {what} ({}), which has {avail}",
                            off + size,
                            t.desc
                        ))));
                    }
                    gpu.check_binding_size(&ctx(&format!("{what} {}", t.desc)), size)?;
                    let abs = t.offset + off;
                    if abs % storage_align != 0 {
                        return Err(Error::Graph(ctx(&format!(
                            "binds {what} at byte offset {abs}, not a multiple of min_storage_buffer_offset_alignment = {storage_align}"
                        ))));
                    }
                    resources.push((t.buffer.clone(), abs, size));
                }
                let key = PipelineKey {
                    shader: d.shader,
                    entry: d.entry,
                    dtype: d.dtype,
                    constants: d
                        .constants
                        .iter()
                        .map(|(k, v)| (k.clone(), v.to_bits()))
                        .collect(),
                    bindings: d.binding_kinds.to_vec(),
                };
                let pipeline = gpu.pipeline(&key)?;
                let mut entries = vec![wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &uniforms,
                        offset: 0,
                        size: std::num::NonZeroU64::new(slot),
                    }),
                }];
                for (i, (buf, off, size)) in resources.iter().enumerate() {
                    entries.push(wgpu::BindGroupEntry {
                        binding: i as u32 + 1,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: buf,
                            offset: *off,
                            size: std::num::NonZeroU64::new(*size),
                        }),
                    });
                }
                let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some(&node.name),
                    layout: &pipeline.layout,
                    entries: &entries,
                });
                let label = match d.label {
                    Some(l) => format!("{}.{l}", node.op.name()),
                    None => node.op.name().to_string(),
                };
                let step = Step {
                    pipeline,
                    bind_group,
                    uniform_offset: (arena_slot * stride) as u32,
                    workgroups: d.workgroups,
                    node: ni,
                    label,
                    cost: Cost {
                        flops: node_cost.flops * share,
                        bytes: node_cost.bytes * share,
                    },
                };
                arena_slot += 1;
                if is_setup {
                    setup_steps.push(step);
                } else {
                    steps.push(step);
                }
            }
            nodes.push(NodeInfo {
                name: node.name.clone(),
                op: node.op.name(),
                outputs: node.outputs.iter().map(|v| tensor(*v)).collect(),
                steps: first_step..steps.len(),
            });
        }
        let outputs = graph
            .outputs
            .iter()
            .map(|(n, v)| (n.clone(), tensor(*v)))
            .collect();
        if !setup_steps.is_empty() {
            // Queued before any run's submit, so every run sees the derived buffers.
            let mut encoder = gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("setup"),
                });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                record_steps(&setup_steps, &mut pass);
            }
            gpu.queue.submit([encoder.finish()]);
        }
        let exec = Executable {
            steps,
            nodes,
            inputs,
            outputs,
            memory,
            adapter: gpu.adapter_name(),
            _uniforms: uniforms,
        };
        if gpu.pipelines.logs() {
            exec.log_first_dispatches(gpu)?;
        }
        Ok(exec)
    }

    /// `ARDUP_LOG_PIPELINES=1`: runs the new graph once on its zero inputs, one submit per
    /// dispatch, and prints the dispatches that took 20 ms or more. On lavapipe a kernel's first
    /// dispatch with a new shape includes its LLVM compile (the driver inlines shape uniforms),
    /// so this names what a cold shader cache pays for.
    fn log_first_dispatches(&self, gpu: &Gpu) -> Result<()> {
        let started = std::time::Instant::now();
        for s in &self.steps {
            let t = std::time::Instant::now();
            let mut encoder = gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                pass.set_pipeline(&s.pipeline.pipeline);
                pass.set_bind_group(0, &s.bind_group, &[s.uniform_offset]);
                pass.dispatch_workgroups(s.workgroups[0], s.workgroups[1], s.workgroups[2]);
            }
            gpu.queue.submit([encoder.finish()]);
            gpu.wait()?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            if ms >= 20.0 {
                eprintln!(
                    "first dispatch {ms:.0} ms: {} (node `{}`)",
                    s.pipeline.name, self.nodes[s.node].name
                );
            }
        }
        eprintln!(
            "graph of {} dispatches: {:.1} s dispatch by dispatch on its first run",
            self.steps.len(),
            started.elapsed().as_secs_f64()
        );
        Ok(())
    }

    pub fn memory(&self) -> &MemoryReport {
        &self.memory
    }

    pub fn dispatch_count(&self) -> usize {
        self.steps.len()
    }

    /// The executable's own buffer for input `name` (write into it, or copy into it on the GPU).
    pub fn input(&self, name: &str) -> Result<&Tensor> {
        self.inputs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t)
            .ok_or_else(|| {
                let names: Vec<_> = self.inputs.iter().map(|(n, _)| n.as_str()).collect();
                Error::Graph(format!("no input `{name}`; inputs are {names:?}"))
            })
    }

    /// Uploads `host` into input `name` (queued; takes effect at the next submit).
    pub fn set_input(&self, gpu: &Gpu, name: &str, host: &HostTensor) -> Result<()> {
        let t = self.input(name)?;
        if host.shape != t.desc.shape {
            return Err(Error::Graph(format!(
                "input `{name}`: expected shape {:?}, got {:?}",
                t.desc.shape, host.shape
            )));
        }
        gpu.queue
            .write_buffer(&t.buffer, t.offset, &host.to_bytes(t.desc.dtype));
        Ok(())
    }

    /// Output `name`: a view of the executable's buffer, overwritten by the next run.
    pub fn output(&self, name: &str) -> Result<&Tensor> {
        self.outputs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t)
            .ok_or_else(|| Error::Graph(format!("no output `{name}`")))
    }

    pub fn outputs(&self) -> Vec<(String, Tensor)> {
        self.outputs.clone()
    }

    /// Records every dispatch into `pass`. Call it several times into one pass to replay the
    /// graph with no CPU round trip in between.
    pub fn record(&self, pass: &mut wgpu::ComputePass<'_>) {
        record_steps(&self.steps, pass);
    }

    /// Records the whole graph as one compute pass of `encoder`.
    pub fn encode(&self, encoder: &mut wgpu::CommandEncoder) {
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("graph"),
            timestamp_writes: None,
        });
        self.record(&mut pass);
    }

    /// One pass, one submit. Does not wait; a download waits.
    pub fn run(&self, gpu: &Gpu) -> Result<()> {
        let mut encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("graph"),
            });
        self.encode(&mut encoder);
        gpu.queue.submit([encoder.finish()]);
        Ok(())
    }

    /// Downloads all outputs, by name.
    pub fn download_outputs(&self, gpu: &Gpu) -> Result<Vec<(String, HostTensor)>> {
        self.outputs
            .iter()
            .map(|(n, t)| Ok((n.clone(), t.download(gpu)?)))
            .collect()
    }

    /// Debug mode: submits node by node, reads every output back, and fails at the first node
    /// whose output holds NaN or Inf, naming it.
    pub fn run_debug(&self, gpu: &Gpu) -> Result<()> {
        for node in &self.nodes {
            let mut encoder = gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some(&node.name),
                });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&node.name),
                    timestamp_writes: None,
                });
                for s in &self.steps[node.steps.clone()] {
                    pass.set_pipeline(&s.pipeline.pipeline);
                    pass.set_bind_group(0, &s.bind_group, &[s.uniform_offset]);
                    pass.dispatch_workgroups(s.workgroups[0], s.workgroups[1], s.workgroups[2]);
                }
            }
            gpu.queue.submit([encoder.finish()]);
            for (i, t) in node.outputs.iter().enumerate() {
                let h = t.download(gpu)?;
                let nan = h.data.iter().filter(|v| v.is_nan()).count();
                let inf = h.data.iter().filter(|v| v.is_infinite()).count();
                if nan + inf > 0 {
                    let first = h.data.iter().position(|v| !v.is_finite()).unwrap_or(0);
                    return Err(Error::NonFinite {
                        node: node.name.clone(),
                        op: node.op.to_string(),
                        output: i,
                        what: format!(
                            "{nan} NaN and {inf} Inf of {} values (first at flat index {first})",
                            h.numel()
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    /// Runs once with a timestamp pair around every dispatch (one pass each) and returns the
    /// per-op table. Needs TIMESTAMP_QUERY.
    pub fn profile(&self, gpu: &Gpu) -> Result<ProfileReport> {
        if !gpu.supports_timestamps() {
            return Err(Error::Invalid(format!(
                "{} does not offer TIMESTAMP_QUERY; profiling is unavailable",
                gpu.adapter_name()
            )));
        }
        let period = gpu.queue.get_timestamp_period() as f64;
        let mut report = ProfileReport::new(self.adapter.clone());
        const CHUNK: usize = 2048; // wgpu caps a query set at 4096 queries
        for chunk in self.steps.chunks(CHUNK) {
            let n = chunk.len() as u32 * 2;
            let queries = gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("profile"),
                ty: wgpu::QueryType::Timestamp,
                count: n,
            });
            let resolve = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("profile resolve"),
                size: n as u64 * 8,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let mut encoder = gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("profile"),
                });
            for (i, s) in chunk.iter().enumerate() {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&s.label),
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: &queries,
                        beginning_of_pass_write_index: Some(2 * i as u32),
                        end_of_pass_write_index: Some(2 * i as u32 + 1),
                    }),
                });
                pass.set_pipeline(&s.pipeline.pipeline);
                pass.set_bind_group(0, &s.bind_group, &[s.uniform_offset]);
                pass.dispatch_workgroups(s.workgroups[0], s.workgroups[1], s.workgroups[2]);
            }
            encoder.resolve_query_set(&queries, 0..n, &resolve, 0);
            gpu.queue.submit([encoder.finish()]);
            let bytes = gpu.read_buffer(&resolve, 0, n as u64 * 8)?;
            let stamps: Vec<u64> = bytemuck::pod_collect_to_vec(&bytes);
            for (i, s) in chunk.iter().enumerate() {
                let ns = stamps[2 * i + 1].saturating_sub(stamps[2 * i]) as f64 * period;
                report.record(
                    &self.nodes[s.node].name,
                    &s.label,
                    ns,
                    s.cost.flops,
                    s.cost.bytes,
                );
            }
        }
        Ok(report)
    }
}

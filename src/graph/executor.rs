use std::sync::Arc;

use super::builder::{Graph, Node, Source};
use super::plan::{self, Interval};
use super::ValueId;
use crate::error::{Error, Result};
use crate::gpu::{Gpu, PipelineKey, ProfileReport};
use crate::ops::{Bind, Cost, Dispatch, KernelPlan, Slot};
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

/// Last reader of each root value (outputs: past the last node), so dead values share buffers.
fn last_uses(graph: &Graph) -> Vec<Option<usize>> {
    let end = graph.nodes.len();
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
    last_use
}

/// A node's input and output descriptions, as its op's `plan` and `cost` take them.
fn node_descs(graph: &Graph, node: &Node) -> (Vec<TensorDesc>, Vec<TensorDesc>) {
    let descs = |vs: &[ValueId]| vs.iter().map(|v| graph.values[v.0].desc.clone()).collect();
    (descs(&node.inputs), descs(&node.outputs))
}

/// Each node's kernel plan, first because its scratch sizes join the memory plan.
fn plan_nodes(graph: &Graph, gpu: &Gpu) -> Result<Vec<KernelPlan>> {
    let mut plans: Vec<KernelPlan> = Vec::with_capacity(graph.nodes.len());
    for node in &graph.nodes {
        let (ins, outs) = node_descs(graph, node);
        let p = node.op.plan(gpu, &ins, &outs).map_err(|e| match e {
            Error::Shape { op, message } => Error::Shape {
                op: format!("{op} (node `{}`)", node.name),
                message,
            },
            other => other,
        })?;
        plans.push(p);
    }
    Ok(plans)
}

/// Setup that reads a graph input cannot run once at build time: it joins every run's dispatches.
fn move_non_constant_setup(graph: &Graph, plans: &mut [KernelPlan]) {
    let is_constant =
        |v: &ValueId| matches!(graph.values[graph.root(*v).0].source, Source::Constant(_));
    for (node, p) in graph.nodes.iter().zip(plans.iter_mut()) {
        let reads_constants_only = p
            .setup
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
}

/// Buffers ops keep across runs, outside the memory plan since they outlive every node.
fn allocate_persistent(
    graph: &Graph,
    gpu: &Gpu,
    plans: &[KernelPlan],
) -> Result<(Vec<Vec<Tensor>>, u64)> {
    let mut persistent_bytes = 0u64;
    let persistent = plans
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
                    let buffer = Arc::new(gpu.create_storage_buffer(bytes, "persistent"));
                    Ok(Tensor::from_buffer(
                        buffer,
                        0,
                        TensorDesc::f32([bytes as usize / 4]),
                    ))
                })
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<_>>()?;
    Ok((persistent, persistent_bytes))
}

/// What the memory plan shares buffers between: live intervals of node outputs and scratch.
struct MemoryRequests {
    intervals: Vec<Interval>,
    /// The interval of each value a node produces (`None` for inputs, constants and views).
    of_value: Vec<Option<usize>>,
    /// The intervals of each node's scratch buffers, in `KernelPlan::scratch` order.
    scratch: Vec<Vec<usize>>,
}

/// Node outputs live from their node to their last reader, scratch only during its node.
fn memory_requests(
    graph: &Graph,
    gpu: &Gpu,
    plans: &[KernelPlan],
    last_use: &[Option<usize>],
) -> Result<MemoryRequests> {
    let mut intervals: Vec<Interval> = Vec::new();
    let mut of_value: Vec<Option<usize>> = vec![None; graph.values.len()];
    for (vi, v) in graph.values.iter().enumerate() {
        if let Source::Node { node, .. } = v.source {
            let bytes = v.desc.buffer_bytes();
            gpu.check_buffer_size(&format!("`{}` {}", v.name, v.desc), bytes)?;
            of_value[vi] = Some(intervals.len());
            intervals.push(Interval {
                first: node,
                last: last_use[vi].unwrap_or(node).max(node),
                bytes,
            });
        }
    }
    let mut scratch: Vec<Vec<usize>> = Vec::with_capacity(plans.len());
    for (ni, p) in plans.iter().enumerate() {
        let mut ids = Vec::new();
        for &bytes in &p.scratch {
            ids.push(intervals.len());
            intervals.push(Interval {
                first: ni,
                last: ni,
                bytes: align(bytes.max(16), 16),
            });
        }
        scratch.push(ids);
    }
    Ok(MemoryRequests {
        intervals,
        of_value,
        scratch,
    })
}

/// Tensors by name: the executable's inputs and outputs.
type NamedTensors = Vec<(String, Tensor)>;

/// A tensor for every value (input, constant, planned intermediate, view) and the inputs by name.
fn resolve_values(
    graph: &Graph,
    gpu: &Gpu,
    mplan: &plan::MemoryPlan,
    objects: &[Arc<wgpu::Buffer>],
    requests: &MemoryRequests,
    memory: &mut MemoryReport,
) -> Result<(Vec<Tensor>, NamedTensors)> {
    let mut tensors: Vec<Tensor> = Vec::with_capacity(graph.values.len());
    let mut inputs = Vec::new();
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
                let o = mplan.assignment[requests.of_value[vi].expect("node value requested")];
                Tensor::from_buffer(objects[o].clone(), 0, v.desc.clone())
            }
            Source::View(base) => {
                let b = tensors.get(base.0).expect("views follow their base");
                Tensor::from_buffer(b.buffer.clone(), b.offset, v.desc.clone())
            }
        };
        tensors.push(t);
    }
    Ok((tensors, inputs))
}

/// Each node's scratch as f32 tensors over their planned buffers, so bindings resolve uniformly.
fn scratch_tensors(
    mplan: &plan::MemoryPlan,
    objects: &[Arc<wgpu::Buffer>],
    requests: &MemoryRequests,
) -> Vec<Vec<Tensor>> {
    let tensor = |r: usize| {
        let o = mplan.assignment[r];
        Tensor::from_buffer(
            objects[o].clone(),
            0,
            TensorDesc::f32([requests.intervals[r].bytes as usize / 4]),
        )
    };
    requests
        .scratch
        .iter()
        .map(|ids| ids.iter().map(|&r| tensor(r)).collect())
        .collect()
}

/// Every tensor a binding can name, once buffers are allocated.
struct Storage {
    /// Per value.
    values: Vec<Tensor>,
    /// Per node, per `KernelPlan::scratch` entry.
    scratch: Vec<Vec<Tensor>>,
    /// Per node, per `KernelPlan::persistent` entry.
    persistent: Vec<Vec<Tensor>>,
}

impl Storage {
    /// The tensor behind `slot` of node `ni` (`None`: no such slot) and its name for messages.
    fn slot(&self, node: &Node, ni: usize, slot: Slot) -> (Option<&Tensor>, String) {
        match slot {
            Slot::Input(i) => (
                node.inputs.get(i).map(|v| &self.values[v.0]),
                format!("input {i}"),
            ),
            Slot::Output(i) => (
                node.outputs.get(i).map(|v| &self.values[v.0]),
                format!("output {i}"),
            ),
            Slot::Scratch(i) => (self.scratch[ni].get(i), format!("scratch {i}")),
            Slot::Persistent(i) => (self.persistent[ni].get(i), format!("persistent {i}")),
        }
    }
}

/// Every dispatch's parameters in one buffer, `stride` apart, bound with a dynamic offset each.
struct Uniforms {
    buffer: wgpu::Buffer,
    /// Bytes bound per dispatch (the largest parameter block, aligned).
    slot: u64,
    stride: u64,
    bytes: u64,
}

/// Packs every dispatch's parameter block, in step order, so one buffer serves the whole graph.
fn uniform_arena(gpu: &Gpu, plans: &[KernelPlan]) -> Result<Uniforms> {
    let blocks = || {
        plans
            .iter()
            .flat_map(|p| p.setup.iter().chain(&p.dispatches))
    };
    let max_params = blocks().map(|d| d.params.len() as u64).max().unwrap_or(0);
    let slot = align(max_params.max(16), 16);
    if slot > gpu.limits.max_uniform_buffer_binding_size {
        return Err(Error::Graph(format!(
            "a parameter block of {slot} bytes exceeds max_uniform_buffer_binding_size"
        )));
    }
    let stride = align(slot, gpu.limits.min_uniform_buffer_offset_alignment as u64);
    let n_dispatches = blocks().count();
    let mut arena = vec![0u8; (stride * n_dispatches.max(1) as u64) as usize];
    for (k, d) in blocks().enumerate() {
        let at = k * stride as usize;
        arena[at..at + d.params.len()].copy_from_slice(&d.params);
    }
    use wgpu::util::DeviceExt;
    let buffer = gpu
        .device
        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("uniform arena"),
            contents: &arena,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        });
    Ok(Uniforms {
        buffer,
        slot,
        stride,
        bytes: arena.len() as u64,
    })
}

/// Names the node (and op) a dispatch error comes from.
fn node_context(node: &Node, what: &str) -> String {
    format!("node `{}` ({}) {what}", node.name, node.op.name())
}

/// Turns dispatches into steps (pipeline, bind group, uniform offset) over allocated storage.
struct StepBuilder<'a> {
    gpu: &'a Gpu,
    storage: &'a Storage,
    uniforms: &'a Uniforms,
}

impl StepBuilder<'_> {
    /// Run steps, build-time setup steps and the node table, in graph order (setup first per node).
    fn build(
        &self,
        graph: &Graph,
        plans: Vec<KernelPlan>,
    ) -> Result<(Vec<Step>, Vec<Step>, Vec<NodeInfo>)> {
        let n_dispatches: usize = plans
            .iter()
            .map(|p| p.setup.len() + p.dispatches.len())
            .sum();
        let mut steps = Vec::with_capacity(n_dispatches);
        let mut setup_steps = Vec::new();
        let mut arena_slot = 0u64;
        let mut nodes = Vec::with_capacity(graph.nodes.len());
        for (ni, (node, p)) in graph.nodes.iter().zip(plans).enumerate() {
            let (ins, outs) = node_descs(graph, node);
            let node_cost = node.op.cost(&ins, &outs);
            let share = 1.0 / p.dispatches.len().max(1) as f64;
            let cost = Cost {
                flops: node_cost.flops * share,
                bytes: node_cost.bytes * share,
            };
            let first_step = steps.len();
            let once = p.setup.iter().map(|d| (d, true));
            for (d, is_setup) in once.chain(p.dispatches.iter().map(|d| (d, false))) {
                let step = self.step(node, ni, d, arena_slot, cost)?;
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
                outputs: node
                    .outputs
                    .iter()
                    .map(|v| self.storage.values[v.0].clone())
                    .collect(),
                steps: first_step..steps.len(),
            });
        }
        Ok((steps, setup_steps, nodes))
    }

    /// One dispatch as a step, its parameters at `arena_slot` of the uniform arena.
    fn step(
        &self,
        node: &Node,
        ni: usize,
        d: &Dispatch,
        arena_slot: u64,
        cost: Cost,
    ) -> Result<Step> {
        self.check_limits(node, d)?;
        let resources = d
            .bindings
            .iter()
            .map(|b| self.resource(node, ni, b))
            .collect::<Result<Vec<_>>>()?;
        let pipeline = self.gpu.pipeline(&pipeline_key(d))?;
        let bind_group = self.bind_group(node, &pipeline, &resources);
        let label = match d.label {
            Some(l) => format!("{}.{l}", node.op.name()),
            None => node.op.name().to_string(),
        };
        Ok(Step {
            pipeline,
            bind_group,
            uniform_offset: (arena_slot * self.uniforms.stride) as u32,
            workgroups: d.workgroups,
            node: ni,
            label,
            cost,
        })
    }

    /// Rejects a dispatch over the adapter's limits or binding other than its kernel declares.
    fn check_limits(&self, node: &Node, d: &Dispatch) -> Result<()> {
        let max_wg = self.gpu.limits.max_compute_workgroups_per_dimension;
        let max_bindings = self.gpu.limits.max_storage_buffers_per_shader_stage as usize;
        if d.workgroups.iter().any(|&w| w > max_wg) {
            return Err(Error::DispatchLimit {
                op: node_context(node, d.entry),
                workgroups: d.workgroups,
                limit: max_wg,
            });
        }
        d.check_bindings()
            .map_err(|m| Error::Graph(node_context(node, &m)))?;
        if d.bindings.len() > max_bindings {
            return Err(Error::Graph(node_context(
                node,
                &format!(
                    "uses {} storage bindings; the adapter allows {max_bindings}",
                    d.bindings.len()
                ),
            )));
        }
        Ok(())
    }

    /// The (buffer, offset, size) one binding names, checked against its tensor and the limits.
    fn resource(&self, node: &Node, ni: usize, b: &Bind) -> Result<(Arc<wgpu::Buffer>, u64, u64)> {
        let ctx = |what: &str| node_context(node, what);
        let storage_align = self.gpu.limits.min_storage_buffer_offset_alignment as u64;
        let (t, what) = self.storage.slot(node, ni, b.slot);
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
        self.gpu
            .check_binding_size(&ctx(&format!("{what} {}", t.desc)), size)?;
        let abs = t.offset + off;
        if abs % storage_align != 0 {
            return Err(Error::Graph(ctx(&format!(
                "binds {what} at byte offset {abs}, not a multiple of min_storage_buffer_offset_alignment = {storage_align}"
            ))));
        }
        Ok((t.buffer.clone(), abs, size))
    }

    /// The step's bind group: its uniform slot at binding 0, then its storage bindings from 1.
    fn bind_group(
        &self,
        node: &Node,
        pipeline: &CompiledPipeline,
        resources: &[(Arc<wgpu::Buffer>, u64, u64)],
    ) -> wgpu::BindGroup {
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.uniforms.buffer,
                offset: 0,
                size: std::num::NonZeroU64::new(self.uniforms.slot),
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
        self.gpu
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(&node.name),
                layout: &pipeline.layout,
                entries: &entries,
            })
    }
}

/// A dispatch's pipeline cache key, so equal kernels share one compiled pipeline.
fn pipeline_key(d: &Dispatch) -> PipelineKey {
    PipelineKey {
        shader: d.shader,
        entry: d.entry,
        dtype: d.dtype,
        constants: d
            .constants
            .iter()
            .map(|(k, v)| (k.clone(), v.to_bits()))
            .collect(),
        bindings: d.binding_kinds.to_vec(),
    }
}

/// Queues build-time setup before any run's submit, so every run sees what it derives.
fn submit_setup(gpu: &Gpu, setup_steps: &[Step]) {
    if setup_steps.is_empty() {
        return;
    }
    let mut encoder = gpu
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("setup"),
        });
    {
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
        record_steps(setup_steps, &mut pass);
    }
    gpu.queue.submit([encoder.finish()]);
}

impl Executable {
    /// Plans kernels and memory, allocates, builds every step once and submits the setup steps.
    pub(crate) fn compile(graph: Graph, gpu: &Gpu) -> Result<Executable> {
        let last_use = last_uses(&graph);
        let mut plans = plan_nodes(&graph, gpu)?;
        move_non_constant_setup(&graph, &mut plans);
        let (persistent, persistent_bytes) = allocate_persistent(&graph, gpu, &plans)?;
        let requests = memory_requests(&graph, gpu, &plans, &last_use)?;
        let mplan = plan::greedy_by_size(&requests.intervals);
        let objects: Vec<Arc<wgpu::Buffer>> = mplan
            .objects
            .iter()
            .map(|&b| Arc::new(gpu.create_storage_buffer(b, "intermediate")))
            .collect();
        let mut memory = MemoryReport {
            planned_bytes: mplan.total_bytes(),
            unplanned_bytes: requests.intervals.iter().map(|r| r.bytes).sum(),
            peak_live_bytes: plan::peak_live_bytes(&requests.intervals),
            buffers: objects.len(),
            persistent_bytes,
            ..Default::default()
        };
        let (values, inputs) =
            resolve_values(&graph, gpu, &mplan, &objects, &requests, &mut memory)?;
        let storage = Storage {
            values,
            scratch: scratch_tensors(&mplan, &objects, &requests),
            persistent,
        };
        let uniforms = uniform_arena(gpu, &plans)?;
        memory.uniform_bytes = uniforms.bytes;
        let builder = StepBuilder {
            gpu,
            storage: &storage,
            uniforms: &uniforms,
        };
        let (steps, setup_steps, nodes) = builder.build(&graph, plans)?;
        let outputs = graph
            .outputs
            .iter()
            .map(|(n, v)| (n.clone(), storage.values[v.0].clone()))
            .collect();
        submit_setup(gpu, &setup_steps);
        let exec = Executable {
            steps,
            nodes,
            inputs,
            outputs,
            memory,
            adapter: gpu.adapter_name(),
            _uniforms: uniforms.buffer,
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

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::ops::{self, Op};
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};

/// A value in the graph. Values are created in order, so insertion order is a topological order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ValueId(pub(crate) usize);

#[derive(Debug, Clone)]
pub(crate) enum Source {
    /// Fed by the caller before each run; the executable owns its buffer.
    Input,
    /// Bound in place (weights).
    Constant(Tensor),
    /// Output `index` of node `node`.
    Node { node: usize },
    /// Same storage as another value, new shape (free reshape).
    View(ValueId),
}

#[derive(Debug, Clone)]
pub(crate) struct Value {
    pub name: String,
    pub desc: TensorDesc,
    pub source: Source,
}

#[derive(Debug, Clone)]
pub(crate) struct Node {
    pub name: String,
    pub op: Arc<dyn Op>,
    pub inputs: Vec<ValueId>,
    pub outputs: Vec<ValueId>,
}

/// Graph builder. Every `op` call runs the op's shape rule at once, so a model that builds has
/// consistent shapes.
#[derive(Debug, Default, Clone)]
pub struct Graph {
    pub(crate) values: Vec<Value>,
    pub(crate) nodes: Vec<Node>,
    pub(crate) outputs: Vec<(String, ValueId)>,
}

impl Graph {
    pub fn new() -> Self {
        Self::default()
    }

    fn push(&mut self, name: &str, desc: TensorDesc, source: Source) -> ValueId {
        self.values.push(Value {
            name: name.to_string(),
            desc,
            source,
        });
        ValueId(self.values.len() - 1)
    }

    pub fn input(&mut self, name: &str, desc: TensorDesc) -> ValueId {
        self.push(name, desc, Source::Input)
    }

    pub fn constant(&mut self, name: &str, tensor: Tensor) -> ValueId {
        let desc = tensor.desc.clone();
        self.push(name, desc, Source::Constant(tensor))
    }

    /// Adds a single-output op.
    pub fn op(&mut self, name: &str, op: impl Op + 'static, inputs: &[ValueId]) -> Result<ValueId> {
        let outs = self.op_multi(name, op, inputs)?;
        match outs.as_slice() {
            [one] => Ok(*one),
            _ => Err(Error::Graph(format!(
                "node `{name}` has {} outputs; use op_multi",
                outs.len()
            ))),
        }
    }

    pub fn op_multi(
        &mut self,
        name: &str,
        op: impl Op + 'static,
        inputs: &[ValueId],
    ) -> Result<Vec<ValueId>> {
        for v in inputs {
            if v.0 >= self.values.len() {
                return Err(Error::Graph(format!(
                    "node `{name}`: unknown input value {}",
                    v.0
                )));
            }
        }
        let descs: Vec<TensorDesc> = inputs
            .iter()
            .map(|v| self.values[v.0].desc.clone())
            .collect();
        let out_descs = op.infer(&descs).map_err(|e| match e {
            Error::Shape { op, message } => Error::Shape {
                op: format!("{op} (node `{name}`)"),
                message,
            },
            other => other,
        })?;
        let node = self.nodes.len();
        let outputs = out_descs
            .into_iter()
            .enumerate()
            .map(|(index, d)| {
                let vname = if index == 0 {
                    name.to_string()
                } else {
                    format!("{name}:{index}")
                };
                self.push(&vname, d, Source::Node { node })
            })
            .collect::<Vec<_>>();
        self.nodes.push(Node {
            name: name.to_string(),
            op: Arc::new(op),
            inputs: inputs.to_vec(),
            outputs: outputs.clone(),
        });
        Ok(outputs)
    }

    /// Free reshape: a view of `v` with a new shape (same element count).
    pub fn reshape(&mut self, v: ValueId, shape: impl Into<Vec<usize>>) -> Result<ValueId> {
        let src = self.values[v.0].clone();
        let shape = shape.into();
        if shape.iter().product::<usize>() != src.desc.numel() {
            return Err(Error::Graph(format!(
                "cannot reshape `{}` {:?} to {shape:?}",
                src.name, src.desc.shape
            )));
        }
        let name = format!("{}.view", src.name);
        Ok(self.push(&name, src.desc.with_shape(shape), Source::View(v)))
    }

    pub fn output(&mut self, name: &str, v: ValueId) {
        self.outputs.push((name.to_string(), v));
    }

    pub fn desc(&self, v: ValueId) -> &TensorDesc {
        &self.values[v.0].desc
    }

    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// The value a view ultimately aliases.
    pub(crate) fn root(&self, mut v: ValueId) -> ValueId {
        while let Source::View(base) = self.values[v.0].source {
            v = base;
        }
        v
    }

    pub fn compile(self, gpu: &Gpu) -> Result<super::Executable> {
        super::Executable::compile(self, gpu)
    }

    /// Runs the graph with the ops' CPU references (constants are downloaded once). Returns the
    /// graph outputs by name. This is the oracle the GPU executor is tested against.
    pub fn run_cpu(
        &self,
        gpu: &Gpu,
        inputs: &[(&str, &HostTensor)],
    ) -> Result<Vec<(String, HostTensor)>> {
        let mut vals: Vec<Option<HostTensor>> = vec![None; self.values.len()];
        for (i, v) in self.values.iter().enumerate() {
            match &v.source {
                Source::Input => {
                    let (_, h) = inputs
                        .iter()
                        .find(|(n, _)| *n == v.name)
                        .ok_or_else(|| Error::Graph(format!("missing input `{}`", v.name)))?;
                    if h.shape != v.desc.shape {
                        return Err(Error::Graph(format!(
                            "input `{}`: expected shape {:?}, got {:?}",
                            v.name, v.desc.shape, h.shape
                        )));
                    }
                    vals[i] = Some(h.rounded(v.desc.dtype));
                }
                Source::Constant(t) => vals[i] = Some(t.download(gpu)?),
                Source::View(_) | Source::Node { .. } => {}
            }
        }
        for node in &self.nodes {
            let ins: Vec<HostTensor> = node
                .inputs
                .iter()
                .map(|v| self.host_value(&vals, *v))
                .collect::<Result<_>>()?;
            let refs: Vec<&HostTensor> = ins.iter().collect();
            let dtypes: Vec<DType> = node
                .inputs
                .iter()
                .map(|v| self.values[v.0].desc.dtype)
                .collect();
            let outs = ops::run_cpu_typed(node.op.as_ref(), &refs, &dtypes)?;
            for (o, id) in outs.into_iter().zip(&node.outputs) {
                // Outputs are stored in their dtype on the GPU; mirror that rounding here.
                let dtype = self.values[id.0].desc.dtype;
                vals[id.0] = Some(if dtype == DType::F16 {
                    o.rounded(dtype)
                } else {
                    o
                });
            }
        }
        self.outputs
            .iter()
            .map(|(n, v)| Ok((n.clone(), self.host_value(&vals, *v)?)))
            .collect()
    }

    fn host_value(&self, vals: &[Option<HostTensor>], v: ValueId) -> Result<HostTensor> {
        let root = self.root(v);
        let h = vals[root.0].clone().ok_or_else(|| {
            Error::Graph(format!("value `{}` has no data", self.values[v.0].name))
        })?;
        h.reshape(self.values[v.0].desc.shape.clone())
    }
}

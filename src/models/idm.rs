//! Latent inverse dynamics model (`python/ardup_ref/idm.py`): two adjacent frame latents ->
//! a 7-d action.
//!
//! ```text
//! stem        Conv2d(2C -> channels[0], 3x3, pad 1) on the channel concat [z_t, z_t+1]
//! stages.s    blocks_per_stage residual blocks (GN+SiLU, conv, GN+SiLU, conv, + skip), then
//!             `down` (3x3 stride 2, pad 1) except after the last stage
//! norm_out    GN + SiLU
//! keypoints   (config `keypoints` K > 0) on stage 0's features before its `down`: `kp_norm`
//!             GN + SiLU, `kp_conv` 1x1 to K maps, spatial soft-argmax -> [x_0, y_0, ...]
//! head        Linear(channels[-1] * h * w [+ 2K] -> action_dim) on the C-major flatten,
//!             then the keypoints
//! ```
//!
//! The network predicts a *normalised* target; the dataset statistics in the weights'
//! metadata (`action_mean`, `action_std`) give `y * std + mean`. The metadata's `target` says
//! what that is ([`IdmTarget`]): the action itself, or the tool pose at the pair's second frame,
//! from which [`IdmConfig::actions_from_outputs`] forms the actions.
//!
//! GPU layout choices: 3x3 conv weights are packed at load ([`crate::ops::conv::pack_conv_weight`]);
//! the head is a 1x1 conv over the `[B, C*h*w, 1, 1]` view of the features, which is exactly the C-major
//! flatten followed by `Linear` (its `[out, in]` weight is the `[out, in, 1, 1]` conv weight).

use std::path::Path;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::models::weights::WeightSpec;
use crate::nn::{Conv2d, ConvCfg, Ctx, Fused, GroupNorm, Linear, Loader, Source};
use crate::ops::elementwise::{Binary, BinaryKind};
use crate::ops::keypoints::SpatialSoftArgmax;
use crate::ops::tensor::Concat;
use crate::sim::phases::PHASES;
use crate::sim::primitive::PickPlace;
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};
use crate::weights::WeightFile;

pub const ARCH: &str = "latent_idm";

/// `[x, y, z, roll, pitch, yaw]` of the tool tip, metres and radians.
pub type ToolPose = [f32; 6];

/// What the network predicts for a pair (z_t, z_t+1): config `target`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IdmTarget {
    /// The action a_t (the paper's IDM, and files without `target`). Executed open-loop, the
    /// errors of a plan's actions add up.
    Delta,
    /// The tool pose `[x, y, z, roll, pitch, yaw, suction]` at frame t+1. A plan's actions are
    /// the differences of consecutive poses, the first from the robot's pose at z_0, so the tip
    /// goes where each frame shows it and one frame's error does not carry into the next.
    Pose,
}

impl IdmTarget {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            IdmTarget::Delta => "delta",
            IdmTarget::Pose => "pose",
        }
    }

    fn parse(s: &str) -> std::result::Result<Self, String> {
        match s {
            "delta" => Ok(IdmTarget::Delta),
            "pose" => Ok(IdmTarget::Pose),
            other => Err(format!(
                "config `target` {other:?}: expected \"delta\" or \"pose\""
            )),
        }
    }
}

/// Outputs of a pose-target IDM: the six pose entries, then suction.
const POSE_DIM: usize = 7;

/// What the last output of a pose target is: config `suction`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SuctionOutput {
    /// The suction command, regressed (files without `suction`).
    Regress,
    /// The logit of suction on, trained as a classification: the command is 1 when it is
    /// positive, else 0, so a plan never holds a half-released object.
    Logit,
}

impl SuctionOutput {
    fn parse(s: &str) -> std::result::Result<Self, String> {
        match s {
            "regress" => Ok(SuctionOutput::Regress),
            "logit" => Ok(SuctionOutput::Logit),
            other => Err(format!(
                "config `suction` {other:?}: expected \"regress\" or \"logit\""
            )),
        }
    }
}

/// What the IDM reads (config `input`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum IdmInput {
    /// The VAE's frame latents, `latent_channels` at the latent size.
    #[default]
    Latents,
    /// RGB frames in [-1, 1] at the image size (`latent_channels` 3): a plan's latents go
    /// through the VAE decoder first. A 64 px frame shows the 3 px suction cup that a 16x16
    /// latent blurs into a quarter of one position.
    Frames,
}

impl IdmInput {
    fn parse(s: &str) -> std::result::Result<Self, String> {
        match s {
            "latents" => Ok(IdmInput::Latents),
            "frames" => Ok(IdmInput::Frames),
            other => Err(format!(
                "config `input` {other:?}: expected \"latents\" or \"frames\""
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            IdmInput::Latents => "latents",
            IdmInput::Frames => "frames",
        }
    }
}

/// How a plan's six IDM readings become the chunk the robot executes (`--actions`).
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum ActionDecoding {
    /// Each frame's action as the IDM reads it (the paper's decoding).
    Frames,
    /// CLIPort's action: the pick and place poses read from the six frames
    /// ([`PickPlace::from_actions`]), executed by the pick-and-place primitive. Three frames
    /// show the pick and two the place, so their mean halves much of one frame's error.
    #[default]
    PickPlace,
    /// [`ActionDecoding::PickPlace`] with the turn read from the frames instead of the IDM: the
    /// carried object's silhouette around the pick in x0 matched against the one around the
    /// place in the last frame over all turns ([`crate::ops::turn_match`]). No IDM reads the
    /// turn (29 degrees median error, as predicting none); the match reads it to 12.5 on the
    /// training tasks' validation clips and 21 on Pack Object's test clips, with the last frame
    /// through the VAE as a plan decodes it (`python/scripts/turn_match_probe.py`).
    PickPlaceMatch,
}

pub const ALL_ACTION_DECODINGS: [ActionDecoding; 3] = [
    ActionDecoding::Frames,
    ActionDecoding::PickPlace,
    ActionDecoding::PickPlaceMatch,
];

impl ActionDecoding {
    pub fn name(self) -> &'static str {
        match self {
            ActionDecoding::Frames => "frames",
            ActionDecoding::PickPlace => "pick-place",
            ActionDecoding::PickPlaceMatch => "pick-place-match",
        }
    }

    pub fn parse(s: &str) -> Result<ActionDecoding> {
        ALL_ACTION_DECODINGS
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "unknown action decoding {s:?}; valid: {}",
                    ALL_ACTION_DECODINGS.map(ActionDecoding::name).join(", ")
                ))
            })
    }

    /// Whether the turn is read by matching x0 against the last planned frame.
    pub fn matches_turn(self) -> bool {
        self == ActionDecoding::PickPlaceMatch
    }

    /// Journal lines written before the decoding was recorded executed the frames' actions.
    pub fn legacy() -> ActionDecoding {
        ActionDecoding::Frames
    }
}

impl std::fmt::Display for ActionDecoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Architecture and action statistics, from the weights' metadata `config`.
#[derive(Debug, Clone, PartialEq)]
pub struct IdmConfig {
    pub latent_channels: usize,
    /// [H, W] of one frame latent.
    pub latent_size: [usize; 2],
    pub channels: Vec<usize>,
    pub blocks_per_stage: usize,
    pub norm_groups: usize,
    pub norm_eps: f32,
    pub action_dim: usize,
    pub action_names: Vec<String>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
    pub target: IdmTarget,
    /// Spatial soft-argmax keypoints on stage 0's features (0: none).
    pub keypoints: usize,
    pub suction: SuctionOutput,
    pub input: IdmInput,
    /// The stem also reads the clip's first frame beside (t, t+1) (config `first_frame`): a
    /// pose target's yaw is the turn since the grasp, which two frames of an object already
    /// carried turned cannot show.
    pub first_frame: bool,
}

impl IdmConfig {
    pub fn from_weights(w: &WeightFile) -> Result<Self> {
        w.require_arch(&[ARCH])?;
        let c = w.config()?;
        let size = c.usize_list("latent_size")?;
        let bad = |m: String| Error::file(w.path(), m);
        let latent_size = match size.as_slice() {
            &[h, w] if h > 0 && w > 0 => [h, w],
            _ => {
                return Err(bad(format!(
                    "config `latent_size` must be [H, W], found {size:?}"
                )))
            }
        };
        let action_dim = c.usize_or("action_dim", 7)?;
        let action_names = match c.get("action_names").and_then(|v| v.as_array()) {
            Some(a) => a
                .iter()
                .map(|v| v.as_str().unwrap_or("?").to_string())
                .collect(),
            None => (0..action_dim).map(|i| format!("a{i}")).collect(),
        };
        let target = match c.get("target") {
            None => IdmTarget::Delta,
            Some(v) => IdmTarget::parse(v.as_str().unwrap_or("?")).map_err(bad)?,
        };
        let suction = match c.get("suction") {
            None => SuctionOutput::Regress,
            Some(v) => SuctionOutput::parse(v.as_str().unwrap_or("?")).map_err(bad)?,
        };
        let input = match c.get("input") {
            None => IdmInput::Latents,
            Some(v) => IdmInput::parse(v.as_str().unwrap_or("?")).map_err(bad)?,
        };
        let cfg = IdmConfig {
            latent_channels: c.usize("latent_channels")?,
            latent_size,
            channels: c.usize_list("channels")?,
            blocks_per_stage: c.usize_or("blocks_per_stage", 1)?,
            norm_groups: c.usize_or("norm_groups", 8)?,
            norm_eps: c.f32_or("norm_eps", 1e-5)?,
            action_dim,
            action_names,
            action_mean: c.f32_list("action_mean")?,
            action_std: c.f32_list("action_std")?,
            target,
            keypoints: c.usize_or("keypoints", 0)?,
            suction,
            input,
            first_frame: c.bool_or("first_frame", false)?,
        };
        cfg.validate().map_err(bad)?;
        Ok(cfg)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if self.channels.is_empty() || self.channels.contains(&0) {
            return Err(format!(
                "config `channels` must be non-empty and positive, found {:?}",
                self.channels
            ));
        }
        if let Some(c) = self
            .channels
            .iter()
            .find(|&&c| c % self.norm_groups.max(1) != 0)
        {
            return Err(format!(
                "config: {c} channels not divisible by norm_groups {}",
                self.norm_groups
            ));
        }
        let d = self.action_dim;
        if self.target == IdmTarget::Pose && d != POSE_DIM {
            return Err(format!(
                "config: a pose target has {POSE_DIM} outputs (x, y, z, roll, pitch, yaw, \
                 suction), action_dim is {d}"
            ));
        }
        if self.input == IdmInput::Frames && self.latent_channels != 3 {
            return Err(format!(
                "config: an IDM with input \"frames\" reads RGB (latent_channels 3), found {}",
                self.latent_channels
            ));
        }
        if self.suction == SuctionOutput::Logit && self.target != IdmTarget::Pose {
            return Err("config: a suction logit needs the pose target".into());
        }
        for (what, n) in [
            ("action_mean", self.action_mean.len()),
            ("action_std", self.action_std.len()),
            ("action_names", self.action_names.len()),
        ] {
            if n != d {
                return Err(format!(
                    "config `{what}` has {n} entries, action_dim is {d}"
                ));
            }
        }
        Ok(())
    }

    /// One clip's denormalised outputs, T rows of `action_dim`, as T actions: as they are for a
    /// delta target; for a pose target, row t minus the pose before it (`start` for row 0),
    /// with row t's suction (a logit read as on when positive).
    pub fn actions_from_outputs(&self, outputs: &[f32], start: &ToolPose) -> Vec<f32> {
        match self.target {
            IdmTarget::Delta => outputs.to_vec(),
            IdmTarget::Pose => {
                let mut prev = *start;
                let mut actions = Vec::with_capacity(outputs.len());
                for pose in outputs.chunks_exact(POSE_DIM) {
                    for (p, &q) in prev.iter_mut().zip(pose) {
                        actions.push(q - *p);
                        *p = q;
                    }
                    actions.push(match self.suction {
                        SuctionOutput::Regress => pose[6],
                        SuctionOutput::Logit => f32::from(pose[6] > 0.0),
                    });
                }
                actions
            }
        }
    }

    /// One clip's outputs (T rows) as the actions `decoding` executes from `start`; the
    /// pick-and-place primitive needs a clip of its six phases and 7-d actions.
    pub fn decode_clip(
        &self,
        outputs: &[f32],
        start: &ToolPose,
        decoding: ActionDecoding,
    ) -> Result<Vec<f32>> {
        let actions = self.actions_from_outputs(outputs, start);
        if decoding == ActionDecoding::Frames {
            return Ok(actions);
        }
        let rows: Vec<[f32; 7]> = actions
            .chunks_exact(7)
            .map(|r| r.try_into().expect("chunks of 7"))
            .collect();
        let rows: [[f32; 7]; PHASES] = match rows.try_into() {
            Ok(rows) if self.action_dim == 7 => rows,
            _ => {
                return Err(Error::Invalid(format!(
                    "--actions pick-place reads a clip of {PHASES} 7-d actions; this one has {} \
                     values of {} each (use --actions frames)",
                    outputs.len(),
                    self.action_dim
                )))
            }
        };
        let primitive = PickPlace::from_actions(start, &rows);
        Ok(primitive.actions(start).into_iter().flatten().collect())
    }

    /// The outputs of whole clips, clip-major, as actions: clip k starts from `starts[k]`.
    pub fn clip_actions(
        &self,
        outputs: &[f32],
        starts: &[ToolPose],
        decoding: ActionDecoding,
    ) -> Result<Vec<f32>> {
        let per_clip = outputs.len() / starts.len().max(1);
        let mut out = Vec::with_capacity(outputs.len());
        for (clip, start) in outputs.chunks(per_clip.max(1)).zip(starts) {
            out.extend(self.decode_clip(clip, start, decoding)?);
        }
        Ok(out)
    }

    /// Spatial size after the stride-2 convs (ceil halving, one per stage but the last).
    /// Frames the stem reads per action: (t, t+1), or (x0, t, t+1) with `first_frame`.
    pub fn frames_in(&self) -> usize {
        if self.first_frame {
            3
        } else {
            2
        }
    }

    pub fn out_size(&self) -> [usize; 2] {
        let [mut h, mut w] = self.latent_size;
        for _ in 1..self.channels.len() {
            h = h.div_ceil(2);
            w = w.div_ceil(2);
        }
        [h, w]
    }

    /// Width going into stage `s` block `j`.
    fn block_in(&self, s: usize, j: usize) -> usize {
        match (s, j) {
            (0, 0) => self.channels[0],
            (_, 0) => self.channels[s - 1],
            _ => self.channels[s],
        }
    }

    /// The keys and shapes [`LatentIdm::load`] reads (for files made from a config, such as
    /// random initialisations; loading reports any key this and the layers disagree on).
    pub fn spec(&self) -> WeightSpec {
        let mut spec = WeightSpec::new();
        let ch = &self.channels;
        spec.conv2d(
            "stem",
            ch[0],
            self.frames_in() * self.latent_channels,
            3,
            true,
        );
        for (s, &c) in ch.iter().enumerate() {
            for j in 0..self.blocks_per_stage {
                let p = format!("stages.{s}.blocks.{j}");
                let cin = self.block_in(s, j);
                spec.norm(&format!("{p}.norm1"), cin)
                    .conv2d(&format!("{p}.conv1"), c, cin, 3, true)
                    .norm(&format!("{p}.norm2"), c)
                    .conv2d(&format!("{p}.conv2"), c, c, 3, true);
                if cin != c {
                    spec.conv2d(&format!("{p}.skip"), c, cin, 1, true);
                }
            }
            if s + 1 < ch.len() {
                spec.conv2d(&format!("stages.{s}.down"), c, c, 3, true);
            }
        }
        if self.keypoints > 0 {
            spec.norm("kp_norm", ch[0])
                .conv2d("kp_conv", self.keypoints, ch[0], 1, true);
        }
        let [h, w] = self.out_size();
        spec.norm("norm_out", ch[ch.len() - 1]).linear(
            "head",
            self.action_dim,
            ch[ch.len() - 1] * h * w + 2 * self.keypoints,
            true,
        );
        spec
    }
}

/// The conv layout the IDM's kernels read: 3x3 packed for vec4 output-channel loads, 1x1 as
/// PyTorch stores it.
fn conv_cfg(k: usize, stride: usize) -> ConvCfg {
    if k == 1 {
        ConvCfg::torch(stride)
    } else {
        ConvCfg::packed(stride)
    }
}

fn conv(l: &Loader, prefix: &str, cin: usize, cout: usize, k: usize) -> Result<Conv2d> {
    Conv2d::load(l, prefix, cin, cout, k, conv_cfg(k, 1))
}

/// `stages.s.blocks.j`: GN+SiLU, conv, GN+SiLU, conv, + skip (a 1x1 conv when the width
/// changes).
struct ResBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    norm2: GroupNorm,
    conv2: Conv2d,
    skip: Option<Conv2d>,
}

impl ResBlock {
    fn load(l: &Loader, p: &str, cin: usize, c: usize, cfg: &IdmConfig) -> Result<Self> {
        let norm = |key: &str, c| GroupNorm::load(l, key, cfg.norm_groups, c, cfg.norm_eps);
        Ok(ResBlock {
            norm1: norm(&format!("{p}.norm1"), cin)?,
            conv1: conv(l, &format!("{p}.conv1"), cin, c, 3)?,
            norm2: norm(&format!("{p}.norm2"), c)?,
            conv2: conv(l, &format!("{p}.conv2"), c, c, 3)?,
            skip: if cin != c {
                Some(conv(l, &format!("{p}.skip"), cin, c, 1)?)
            } else {
                None
            },
        })
    }

    fn forward(&self, ctx: &mut Ctx, x: ValueId) -> Result<ValueId> {
        let h = self.norm1.forward(ctx, x, true)?;
        let h = self.conv1.forward(ctx, h)?;
        let h = self.norm2.forward(ctx, h, true)?;
        let skip = match &self.skip {
            Some(s) => s.forward(ctx, x)?,
            None => x,
        };
        let fused = Fused {
            residual: Some(skip),
            ..Fused::default()
        };
        self.conv2.forward_fused(ctx, h, fused)
    }
}

/// `stages.s`: residual blocks, then `down` (3x3 stride 2) except after the last stage.
struct Stage {
    blocks: Vec<ResBlock>,
    down: Option<Conv2d>,
}

/// `kp_norm` (GN + SiLU), `kp_conv` (1x1 to K maps), spatial soft-argmax: [B, 2K].
struct Keypoints {
    norm: GroupNorm,
    conv: Conv2d,
}

impl Keypoints {
    fn forward(&self, ctx: &mut Ctx, x: ValueId) -> Result<ValueId> {
        let h = self.norm.forward(ctx, x, true)?;
        let maps = self.conv.forward(ctx, h)?;
        ctx.g.op("kp_soft_argmax", SpatialSoftArgmax, &[maps])
    }
}

/// The IDM with its weights on the GPU.
pub struct LatentIdm {
    pub config: IdmConfig,
    /// Storage dtype of weights and activations.
    pub dtype: DType,
    stem: Conv2d,
    stages: Vec<Stage>,
    keypoints: Option<Keypoints>,
    norm_out: GroupNorm,
    head: Linear,
    action_std: Tensor,
    action_mean: Tensor,
}

impl std::fmt::Debug for LatentIdm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "LatentIdm({:?}, {})",
            self.config.channels,
            self.dtype.name()
        )
    }
}

impl LatentIdm {
    pub fn open(gpu: &Gpu, path: impl AsRef<Path>, dtype: DType) -> Result<Self> {
        Self::load(gpu, &WeightFile::open(path)?, dtype)
    }

    /// Checks every key (one error lists all missing, misshapen and unused ones), packs conv
    /// weights for the kernels and uploads in `dtype`.
    pub fn load(gpu: &Gpu, w: &WeightFile, dtype: DType) -> Result<Self> {
        let config = IdmConfig::from_weights(w)?;
        let l = Loader::new(gpu, dtype, Source::File(w));
        let c = &config;
        let ch = &c.channels;
        let norm = |key: &str, n| GroupNorm::load(&l, key, c.norm_groups, n, c.norm_eps);
        let stem = conv(&l, "stem", c.frames_in() * c.latent_channels, ch[0], 3)?;
        let mut stages = Vec::with_capacity(ch.len());
        for (s, &width) in ch.iter().enumerate() {
            let blocks = (0..c.blocks_per_stage)
                .map(|j| {
                    let p = format!("stages.{s}.blocks.{j}");
                    ResBlock::load(&l, &p, c.block_in(s, j), width, c)
                })
                .collect::<Result<Vec<_>>>()?;
            let down = if s + 1 < ch.len() {
                let key = format!("stages.{s}.down");
                Some(Conv2d::load(&l, &key, width, width, 3, conv_cfg(3, 2))?)
            } else {
                None
            };
            stages.push(Stage { blocks, down });
        }
        let keypoints = if c.keypoints > 0 {
            Some(Keypoints {
                norm: norm("kp_norm", ch[0])?,
                conv: conv(&l, "kp_conv", ch[0], c.keypoints, 1)?,
            })
        } else {
            None
        };
        let last = ch[ch.len() - 1];
        let [h, w_] = c.out_size();
        let head_in = last * h * w_ + 2 * c.keypoints;
        let norm_out = norm("norm_out", last)?;
        let head = Linear::load_with(&l, "head", head_in, c.action_dim, conv_cfg(1, 1), None)?;
        let stats =
            |name: &str, v: &[f32]| l.upload(name, &HostTensor::new([v.len()], v.to_vec())?);
        let action_std = stats("action_std", &c.action_std)?;
        let action_mean = stats("action_mean", &c.action_mean)?;
        l.finish(ARCH)?;
        Ok(LatentIdm {
            config,
            dtype,
            stem,
            stages,
            keypoints,
            norm_out,
            head,
            action_std,
            action_mean,
        })
    }

    /// Graph for `batch` actions: input `z_pair` [B, F, C, H, W] (F = `frames_in`: frames t,
    /// t+1, after x0 with `first_frame`), outputs `action_norm` (network output) and `action`
    /// (denormalised), both [B, action_dim].
    pub fn build(&self, batch: usize) -> Result<Graph> {
        let c = &self.config;
        let [h, w] = c.latent_size;
        let mut g = Graph::new();
        let f = c.frames_in();
        let z = g.input(
            "z_pair",
            TensorDesc::new([batch, f, c.latent_channels, h, w], self.dtype),
        );
        let x = g.reshape(z, [batch, f * c.latent_channels, h, w])?;
        let ctx = &mut Ctx::new(&mut g, None, self.dtype);
        let mut x = self.stem.forward(ctx, x)?;
        let mut keypoints = None;
        for (s, stage) in self.stages.iter().enumerate() {
            for block in &stage.blocks {
                x = block.forward(ctx, x)?;
            }
            if let (0, Some(kp)) = (s, &self.keypoints) {
                keypoints = Some(kp.forward(ctx, x)?);
            }
            if let Some(down) = &stage.down {
                x = down.forward(ctx, x)?;
            }
        }
        let x = self.norm_out.forward(ctx, x, true)?;
        let feat = ctx.g.desc(x).numel() / batch;
        let mut flat = ctx.g.reshape(x, [batch, feat, 1, 1])?;
        if let Some(kp) = keypoints {
            let kp = ctx.g.reshape(kp, [batch, 2 * c.keypoints, 1, 1])?;
            flat = ctx.g.op("head.concat", Concat { axis: 1 }, &[flat, kp])?;
        }
        let y = self.head.conv.forward(ctx, flat)?;
        let y = ctx.g.reshape(y, [batch, c.action_dim])?;
        let std = ctx.constant("action_std", &self.action_std);
        let mean = ctx.constant("action_mean", &self.action_mean);
        let scaled = ctx
            .g
            .op("denorm.scale", Binary(BinaryKind::Mul), &[y, std])?;
        let action = ctx
            .g
            .op("denorm.shift", Binary(BinaryKind::Add), &[scaled, mean])?;
        g.output("action_norm", y);
        g.output("action", action);
        Ok(g)
    }

    /// Runs `z_pair` [B, F, C, H, W] (see [`LatentIdm::build`]); returns (normalised,
    /// denormalised) actions [B, action_dim].
    pub fn predict(&self, gpu: &Gpu, z_pair: &HostTensor) -> Result<(HostTensor, HostTensor)> {
        let c = &self.config;
        let [h, w] = c.latent_size;
        let want = [
            z_pair.shape.first().copied().unwrap_or(0),
            c.frames_in(),
            c.latent_channels,
            h,
            w,
        ];
        if z_pair.shape != want || want[0] == 0 {
            return Err(Error::shape(
                "latent_idm",
                format!(
                    "z_pair: expected [B >= 1, {}, {}, {h}, {w}], found {:?}",
                    want[1], c.latent_channels, z_pair.shape
                ),
            ));
        }
        let exec = self.build(want[0])?.compile(gpu)?;
        exec.set_input(gpu, "z_pair", z_pair)?;
        exec.run(gpu)?;
        let norm = exec.output("action_norm")?.download(gpu)?;
        let action = exec.output("action")?.download(gpu)?;
        Ok((norm, action))
    }

    /// `latents` [T, C, H, W] (one clip, frames in order) -> T-1 actions [T-1, action_dim] in
    /// dataset units: action i is the step from frame i to frame i+1; `start` is the tool pose
    /// at frame 0 (read by pose-target IDMs only).
    pub fn plan_actions(
        &self,
        gpu: &Gpu,
        latents: &HostTensor,
        start: &ToolPose,
    ) -> Result<HostTensor> {
        let inputs = action_inputs(latents, self.config.first_frame)?;
        let out = self.predict(gpu, &inputs)?.1;
        let actions = self.config.actions_from_outputs(&out.data, start);
        HostTensor::new(out.shape.clone(), actions)
    }
}

/// [T, C, H, W] -> what the IDM reads per action: [T-1, 2, C, H, W] adjacent pairs (frame i,
/// frame i+1), or with `first_frame` [T-1, 3, C, H, W] (frame 0, frame i, frame i+1).
pub fn action_inputs(latents: &HostTensor, first_frame: bool) -> Result<HostTensor> {
    let s = &latents.shape;
    if s.len() != 4 || s[0] < 2 {
        return Err(Error::shape(
            "latent_idm",
            format!("latents: expected [T >= 2, C, H, W], found {s:?}"),
        ));
    }
    let frame: usize = s[1..].iter().product();
    let t = s[0];
    let per_action = if first_frame { 3 } else { 2 };
    let mut data = Vec::with_capacity((t - 1) * per_action * frame);
    for i in 0..t - 1 {
        if first_frame {
            data.extend_from_slice(&latents.data[..frame]);
        }
        data.extend_from_slice(&latents.data[i * frame..(i + 2) * frame]);
    }
    HostTensor::new([t - 1, per_action, s[1], s[2], s[3]], data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(target: IdmTarget) -> IdmConfig {
        IdmConfig {
            latent_channels: 4,
            latent_size: [8, 8],
            channels: vec![8],
            blocks_per_stage: 1,
            norm_groups: 8,
            norm_eps: 1e-5,
            action_dim: 7,
            action_names: (0..7).map(|i| format!("a{i}")).collect(),
            action_mean: vec![0.0; 7],
            action_std: vec![1.0; 7],
            target,
            keypoints: 0,
            suction: SuctionOutput::Regress,
            input: IdmInput::Latents,
            first_frame: false,
        }
    }

    #[test]
    fn pose_outputs_become_steps_between_poses_from_the_start() {
        let poses = [
            [0.3, 0.4, 0.1, 0.0, 0.0, 0.5, 1.0],
            [0.3, 0.2, 0.1, 0.0, 0.0, 0.5, 1.0],
            [0.1, 0.2, 0.2, 0.0, 0.0, -0.5, 0.0],
        ];
        let flat: Vec<f32> = poses.iter().flatten().copied().collect();
        let start = [0.25, 0.45, 0.2, 0.0, 0.0, 0.0];
        let a = config(IdmTarget::Pose).actions_from_outputs(&flat, &start);
        // Executing the actions from the start lands exactly on each pose.
        let mut at = start;
        for (row, pose) in a.chunks(7).zip(&poses) {
            for k in 0..6 {
                at[k] += row[k];
                assert!((at[k] - pose[k]).abs() < 1e-6, "{at:?} vs {pose:?}");
            }
            assert_eq!(row[6], pose[6]);
        }
        assert_eq!(
            config(IdmTarget::Delta).actions_from_outputs(&flat, &start),
            flat
        );
        // Two clips, each from its own start.
        let other = [0.0; 6];
        let two: Vec<f32> = flat.iter().chain(&flat).copied().collect();
        let pose = config(IdmTarget::Pose);
        let mut want = pose.actions_from_outputs(&flat, &start);
        want.extend(pose.actions_from_outputs(&flat, &other));
        assert_eq!(
            pose.clip_actions(&two, &[start, other], ActionDecoding::Frames)
                .unwrap(),
            want
        );
        // The primitive needs a clip of six phases: three poses are refused, naming the flag.
        let err = pose
            .clip_actions(&flat, &[start], ActionDecoding::PickPlace)
            .unwrap_err()
            .to_string();
        assert!(err.contains("--actions frames"), "{err}");
    }

    #[test]
    fn pick_place_decoding_executes_the_primitive_read_from_six_poses() {
        let primitive = PickPlace {
            pick: [0.1, 0.3, 0.02],
            place: [0.35, 0.2, 0.05],
            turn: 0.4,
        };
        let start = [0.25, 0.45, 0.2, 0.0, 0.0, 0.0];
        let want: Vec<f32> = primitive.actions(&start).into_iter().flatten().collect();
        // The poses the primitive passes through, one of them read 6 mm off in y and with
        // suction wrong: the decoding still grasps and releases at the right frames.
        let mut at = start;
        let mut poses = Vec::new();
        for row in want.chunks(7) {
            for k in 0..6 {
                at[k] += row[k];
            }
            poses.extend_from_slice(&at);
            poses.push(row[6]);
        }
        poses[7 + 1] += 0.006;
        poses[2 * 7 + 6] = 0.0;
        let got = config(IdmTarget::Pose)
            .decode_clip(&poses, &start, ActionDecoding::PickPlace)
            .unwrap();
        let suction: Vec<f32> = got.chunks(7).map(|r| r[6]).collect();
        assert_eq!(suction, [0.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        let grasp_y = start[1] + got[1] + got[7 + 1];
        assert!((grasp_y - (0.3 + 0.002)).abs() < 1e-5, "{grasp_y}");
        assert_eq!(
            ActionDecoding::parse("pick-place").unwrap(),
            ActionDecoding::PickPlace
        );
        assert!(ActionDecoding::parse("dense")
            .unwrap_err()
            .to_string()
            .contains("frames"));
    }

    #[test]
    fn a_pose_target_needs_seven_outputs_and_unknown_targets_are_named() {
        let mut c = config(IdmTarget::Pose);
        c.action_dim = 6;
        c.action_mean.pop();
        c.action_std.pop();
        c.action_names.pop();
        assert!(c.validate().unwrap_err().contains("action_dim is 6"));
        assert!(IdmTarget::parse("joints")
            .unwrap_err()
            .contains("\"joints\""));
    }
}

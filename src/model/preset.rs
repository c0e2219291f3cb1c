//! Model presets: every number that sizes the networks (SPEC.md sections 3, 4 and 7), and the
//! KP-FCNN architecture those numbers produce, built by the reference constructor's rules
//! (KEYS.md 1.2) rather than written out by hand, so that `paper` and `tiny` share one graph.

use crate::pyramid::{PyramidSpec, LEVELS};
use crate::{Error, Result};
use std::fmt;
use std::str::FromStr;

/// The 22 entries of the ScannetSLAM architecture (KEYS.md 1.1), in order. Entries before the
/// first `nearest_upsample` are encoder blocks, the rest decoder entries.
pub const ARCHITECTURE: [&str; 22] = [
    "simple",
    "resnetb",
    "resnetb_strided",
    "resnetb",
    "resnetb",
    "resnetb_strided",
    "resnetb_deformable",
    "resnetb_deformable",
    "resnetb_deformable_strided",
    "resnetb_deformable",
    "resnetb_deformable",
    "resnetb_deformable_strided",
    "resnetb_deformable",
    "resnetb_deformable",
    "nearest_upsample",
    "unary",
    "nearest_upsample",
    "unary",
    "nearest_upsample",
    "unary",
    "nearest_upsample",
    "unary",
];

/// NYU40 ids of the 20 classes, in class order (KEYS.md 1.1 without the ignored 0).
pub const NYU40_CLASSES: [i32; 20] = [
    1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39,
];

/// The class of an NYU40 label: `0..20`, or `-1` (ignored by the loss) for every other id.
pub fn nyu40_to_class(label: i32) -> i32 {
    NYU40_CLASSES
        .iter()
        .position(|&id| id == label)
        .map_or(-1, |c| c as i32)
}

/// The first KPConv's weights, `[K, in_features, out / 2]`: what tells a no-colour model.
pub const FIRST_KPCONV: &str = "encoder_blocks.0.KPConv.weights";

/// Encoder blocks whose outputs feed the head: F2, F4 and F5 (SPEC.md 3).
pub const TAP_BLOCKS: [usize; 3] = [4, 10, 13];

/// A named model size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Preset {
    /// The published model, exactly (first_features_dim 64, 1024-wide head, 64 clusters).
    Paper,
    /// The same graph at a size that trains in minutes on two CPU cores through lavapipe.
    Tiny,
}

impl Preset {
    /// The preset of weights that record `own`, when a user asked for `asked` (`--preset`,
    /// which is for weights that name none): a mismatch is an error, not a wall of shapes.
    pub fn of_weights(own: Option<Preset>, asked: Option<Preset>) -> crate::Result<Preset> {
        match (own, asked) {
            (Some(own), Some(asked)) if own != asked => Err(crate::Error::Invalid(format!(
                "the weights are of preset {own}, not {asked}: leave --preset out (it is for \
                 weights that name none)"
            ))),
            (Some(p), _) | (None, Some(p)) => Ok(p),
            (None, None) => Err(crate::Error::Invalid(
                "the weights name no preset: pass --preset paper|tiny".into(),
            )),
        }
    }

    /// The name used on the command line and in weight files.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Tiny => "tiny",
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "paper" => Ok(Preset::Paper),
            "tiny" => Ok(Preset::Tiny),
            other => Err(Error::Invalid(format!(
                "unknown preset {other:?}: use \"paper\" or \"tiny\""
            ))),
        }
    }
}

/// Width of the attention head of `preset` at first width `first`: F5's (16 `first`) for
/// `paper`, half of it for `tiny`.
fn attention_width(preset: Preset, first: usize) -> usize {
    match preset {
        Preset::Paper => first * 16,
        Preset::Tiny => first * 8,
    }
}

/// Everything that sizes the networks and the inputs, for one preset.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    /// The preset this configuration came from.
    pub preset: Preset,
    /// Width of level 0 (`first_features_dim`); every encoder width scales with it.
    pub first_features_dim: usize,
    /// Kernel points per KPConv, one of them at the centre.
    pub kernel_points: usize,
    /// Input feature channels: 4 for `[1, r, g, b]`, 1 for the no-colour model.
    pub in_features: usize,
    /// Semantic classes of the segmentation head.
    pub classes: usize,
    /// Head width `D` (the TE blocks' output width and NetVLAD's feature width): F5's width,
    /// except the `tiny` attention head's, half of it ([`ModelConfig::with_attention`]).
    pub head_width: usize,
    /// Feed-forward width of the standard transformer layer (PyTorch's 2048 = 2 D for `paper`).
    pub ff_width: usize,
    /// Attention heads.
    pub heads: usize,
    /// NetVLAD clusters.
    pub clusters: usize,
    /// Descriptor width.
    pub descriptor_dim: usize,
    /// Points per cloud at most (random subsampling before the pyramid).
    pub max_points: usize,
    /// Grids and neighbourhood radii of the five levels.
    pub pyramid: PyramidSpec,
    /// Kernel radius in grid units (`conv_radius`): kernel radius of level l = 2.5 dl_l.
    pub conv_radius: f32,
    /// Influence extent in grid units (`KP_extent`): sigma of level l = 1.0 dl_l.
    pub kp_extent: f32,
    /// Dropout probability of the head in training.
    pub dropout: f32,
    /// BatchNorm running-statistics momentum.
    pub bn_momentum: f32,
    /// BatchNorm and LayerNorm epsilon.
    pub norm_eps: f32,
    /// LeakyReLU negative slope.
    pub leaky_slope: f32,
    /// `true`: the attention head (TransPRNet); `false`: the "w/o attention" ablation (PRNet:
    /// F2 and F4 through Linear + bias + LeakyReLU, F5 raw, then NetVLAD).
    pub attention: bool,
}

impl ModelConfig {
    /// The configuration of `preset` with the attention head.
    pub fn new(preset: Preset) -> Self {
        let (first, clusters, descriptor_dim, max_points) = match preset {
            Preset::Paper => (64, 64, 256, 9000),
            Preset::Tiny => (8, 8, 32, 2000),
        };
        // F5 is level 4, 16x the first width. The paper's attention head is as wide as F5
        // (in_size * 2^4 = 1024); the tiny one is half as wide (64, SPEC.md 7): its transformer
        // layer, most of a stage-2 step, costs a quarter in projections and half in scores.
        // Without attention F5 goes to NetVLAD raw, so that head is F5's width in both
        // ([`ModelConfig::with_attention`]).
        let head_width = attention_width(preset, first);
        ModelConfig {
            preset,
            first_features_dim: first,
            kernel_points: 15,
            in_features: 4,
            classes: NYU40_CLASSES.len(),
            head_width,
            ff_width: 2 * head_width,
            heads: 4,
            clusters,
            descriptor_dim,
            max_points,
            pyramid: PyramidSpec::default(),
            conv_radius: 2.5,
            kp_extent: 1.0,
            dropout: 0.1,
            bn_momentum: 0.02,
            norm_eps: 1e-5,
            leaky_slope: 0.1,
            attention: true,
        }
    }

    /// The input channels that `weights` were made for: 1 when their first KPConv takes one
    /// channel (the authors' no-colour model, KEYS.md 1.6: `[15, 1, 32]`), 4 for `[1, r, g, b]`;
    /// unchanged when the weights lack that tensor. Any other width is an error.
    pub fn with_input_of(mut self, weights: &crate::model::Weights) -> crate::Result<Self> {
        if let Some(p) = weights.get(FIRST_KPCONV) {
            match p.shape.get(1) {
                Some(&c @ (1 | 4)) => self.in_features = c,
                _ => {
                    return Err(crate::Error::Invalid(format!(
                        "{FIRST_KPCONV} has shape {:?}: KP-FCNN's first convolution takes 1 \
                         ([1], the no-colour model) or 4 ([1, r, g, b]) input channels",
                        p.shape
                    )))
                }
            }
        }
        Ok(self)
    }

    /// The configuration that describes clouds with `weights`: their input channels
    /// ([`ModelConfig::with_input_of`]) and the point cap they were trained at (when they say).
    /// Training runs take the channels only: their cap is their own.
    pub fn describing_with(self, weights: &crate::model::Weights) -> crate::Result<Self> {
        let mut cfg = self.with_input_of(weights)?;
        if let Some(cap) = weights.meta.max_points {
            cfg.max_points = cap;
        }
        Ok(cfg)
    }

    /// The configuration of the no-colour model (`colour` false: input `[1]`) or the usual one.
    pub fn with_colour(mut self, colour: bool) -> Self {
        self.in_features = if colour { 4 } else { 1 };
        self
    }

    /// The same configuration with the attention head switched on or off. The head width
    /// follows: the preset's attention width with attention, F5's width without (F5 goes to
    /// NetVLAD raw); the feed-forward width stays twice the head's.
    pub fn with_attention(mut self, attention: bool) -> Self {
        self.attention = attention;
        self.head_width = if attention {
            attention_width(self.preset, self.first_features_dim)
        } else {
            self.tap_widths()[2]
        };
        self.ff_width = 2 * self.head_width;
        self
    }

    /// Checks the widths fit together: the KPConv bottleneck width (first/4) is at least 1,
    /// every attention width splits into `heads` equal slices, and without attention F5 (fed
    /// raw to NetVLAD) is as wide as the head.
    pub fn validate(&self) -> Result<()> {
        let [f2, f4, f5] = self.tap_widths();
        let problem = if self.first_features_dim < 4 || !self.first_features_dim.is_multiple_of(4) {
            Some(format!(
                "first_features_dim {} must be a positive multiple of 4",
                self.first_features_dim
            ))
        } else if self.attention
            && [f2, f4, f5, self.head_width]
                .iter()
                .any(|w| !w.is_multiple_of(self.heads))
        {
            Some(format!(
                "attention widths {f2}, {f4}, {f5}, {} must divide into {} heads",
                self.head_width, self.heads
            ))
        } else if !self.attention && f5 != self.head_width {
            Some(format!(
                "without attention F5 ({f5} wide) goes to NetVLAD raw, \
                 so the head width must be {f5}, not {}",
                self.head_width
            ))
        } else {
            None
        };
        problem.map_or(Ok(()), |p| {
            Err(Error::Invalid(format!("model configuration: {p}")))
        })
    }

    /// Kernel radius of level `l` in metres (the scale of its kernel points): 0.1 * 2^l.
    pub fn kernel_radius(&self, level: usize) -> f32 {
        self.pyramid.dl[level] * self.conv_radius
    }

    /// Influence extent sigma of level `l` in metres: dl_l.
    pub fn extent(&self, level: usize) -> f32 {
        self.pyramid.dl[level] * self.kp_extent
    }

    /// Widths of the three taps F2, F4, F5 (outputs of blocks 4, 10, 13).
    pub fn tap_widths(&self) -> [usize; 3] {
        let blocks = self.encoder_blocks();
        TAP_BLOCKS.map(|b| blocks[b].out_dim)
    }

    /// The encoder blocks, in order (KEYS.md 1.2).
    pub fn encoder_blocks(&self) -> Vec<EncoderBlock> {
        self.architecture().0
    }

    /// The decoder's unary blocks, in order (the upsampling entries have no weights).
    pub fn decoder_unaries(&self) -> Vec<DecoderUnary> {
        self.architecture().1
    }

    /// Input width of the segmentation head (`head_mlp`): the last decoder unary's output.
    pub fn seg_head_in(&self) -> usize {
        self.decoder_unaries()
            .last()
            .map_or(self.first_features_dim, |u| u.out_dim)
    }

    /// Runs the constructor of KEYS.md 1.2 over [`ARCHITECTURE`].
    fn architecture(&self) -> (Vec<EncoderBlock>, Vec<DecoderUnary>) {
        let mut level = 0usize;
        let mut in_dim = self.in_features;
        let mut out_dim = self.first_features_dim;
        let mut skip_dims = Vec::with_capacity(LEVELS);
        let mut encoder = Vec::new();
        let split = ARCHITECTURE
            .iter()
            .position(|n| n.contains("upsample"))
            .unwrap_or(ARCHITECTURE.len());
        for (index, name) in ARCHITECTURE[..split].iter().enumerate() {
            if is_scale_change(name) {
                skip_dims.push(in_dim);
            }
            encoder.push(self.encoder_block(index, name, level, in_dim, out_dim));
            in_dim = if name.contains("simple") {
                out_dim / 2
            } else {
                out_dim
            };
            if name.contains("pool") || name.contains("strided") {
                level += 1;
                out_dim *= 2;
            }
        }
        let mut decoder = Vec::new();
        for (j, name) in ARCHITECTURE[split..].iter().enumerate() {
            if name.contains("upsample") && j == 0 {
                skip_dims.push(in_dim);
            }
            if j > 0 && ARCHITECTURE[split + j - 1].contains("upsample") {
                in_dim += skip_dims[level];
            }
            if name.contains("unary") {
                decoder.push(DecoderUnary {
                    index: j,
                    level,
                    in_dim,
                    out_dim,
                });
            }
            in_dim = out_dim;
            if name.contains("upsample") {
                level -= 1;
                out_dim /= 2;
            }
        }
        (encoder, decoder)
    }

    fn encoder_block(
        &self,
        index: usize,
        name: &str,
        level: usize,
        in_dim: usize,
        out_dim: usize,
    ) -> EncoderBlock {
        let simple = name.contains("simple");
        let kind = if simple {
            BlockKind::Simple
        } else if name.contains("strided") {
            BlockKind::ResnetStrided
        } else {
            BlockKind::Resnet
        };
        let (conv_in, conv_out) = if simple {
            (in_dim, out_dim / 2)
        } else {
            (out_dim / 4, out_dim / 4)
        };
        EncoderBlock {
            index,
            kind,
            deformable: name.contains("deform"),
            level,
            in_dim,
            out_dim,
            conv_in,
            conv_out,
            has_unary1: !simple && in_dim != out_dim / 4,
            has_shortcut: !simple && in_dim != out_dim,
            radius: self.kernel_radius(level),
            extent: self.extent(level),
        }
    }
}

/// Entries that record a skip connection (KEYS.md 1.2).
fn is_scale_change(name: &str) -> bool {
    ["pool", "strided", "upsample", "global"]
        .iter()
        .any(|k| name.contains(k))
}

/// The type of an encoder block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockKind {
    /// KPConv(in -> out/2) -> BN -> LeakyReLU.
    Simple,
    /// The bottleneck resnet block at one level.
    Resnet,
    /// The bottleneck resnet block that pools to the next level.
    ResnetStrided,
}

/// One encoder block: its widths, its KPConv geometry and which optional unaries it has.
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderBlock {
    /// Architecture index (the `i` of `encoder_blocks.i`).
    pub index: usize,
    /// Simple, resnet or strided resnet.
    pub kind: BlockKind,
    /// Deformable KPConv (offset KPConv + offset bias).
    pub deformable: bool,
    /// Level of the block's input points (a strided block outputs at `level + 1`).
    pub level: usize,
    /// Input width.
    pub in_dim: usize,
    /// Output width (a simple block outputs `out_dim / 2`, as the reference does).
    pub out_dim: usize,
    /// KPConv input width.
    pub conv_in: usize,
    /// KPConv output width.
    pub conv_out: usize,
    /// `unary1` exists (in != out/4).
    pub has_unary1: bool,
    /// `unary_shortcut` exists (in != out).
    pub has_shortcut: bool,
    /// Kernel radius in metres (scale of the kernel points).
    pub radius: f32,
    /// Influence extent sigma in metres.
    pub extent: f32,
}

impl EncoderBlock {
    /// The width this block actually outputs.
    pub fn output_width(&self) -> usize {
        match self.kind {
            BlockKind::Simple => self.conv_out,
            _ => self.out_dim,
        }
    }
}

/// One decoder unary (after a nearest upsampling and the skip concatenation).
#[derive(Clone, Debug, PartialEq)]
pub struct DecoderUnary {
    /// Decoder index `j` (the key prefix is `decoder_blocks.j`).
    pub index: usize,
    /// Level the unary works at.
    pub level: usize,
    /// Input width: upsampled features plus the skip.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
}

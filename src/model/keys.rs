//! The model's parameter names and shapes, in PyTorch `state_dict` order (KEYS.md sections 1
//! and 2), generated from a [`ModelConfig`] by the module grammar of KEYS.md 1.3 and 2.2.
//!
//! The names are the reference code's, so that a converted checkpoint loads name for name:
//! KP-FCNN under `encoder_blocks.*`, `decoder_blocks.*`, `head_mlp`, `head_softmax`; the head
//! under `TE_2`, `TE_4`, `TE_5`, `TE.layers.0`, `vlad_layer` (or, for the "w/o attention"
//! variant, PRNet's `FC_2`, `FC_4`, `vlad_layer`). The two networks share no name, so one
//! file can hold both.

use super::preset::{BlockKind, EncoderBlock, ModelConfig};

/// How a tensor is initialised and whether it is trained (KEYS.md 3.5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Kind {
    /// KPConv `weights` `[K, Cin, Cout]`: kaiming_uniform(a = sqrt 5), fan_in = Cin * Cout.
    KpconvWeights,
    /// Frozen kernel points `[K, 3]` of a KPConv of this kernel radius (metres).
    KernelPoints {
        /// Kernel radius the unit disposition is scaled by.
        radius: f32,
    },
    /// nn.Linear weight `[out, in]`: kaiming_uniform(a = sqrt 5), bound 1/sqrt(in).
    LinearWeight,
    /// nn.Linear bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    LinearBias {
        /// The layer's input width.
        fan_in: usize,
    },
    /// MultiheadAttention `in_proj_weight` `[3d, d]`: xavier_uniform.
    InProjWeight,
    /// A trainable bias initialised to zero (offset_bias, attention biases, BN-free unaries).
    ZeroBias,
    /// BatchNorm / LayerNorm weight: ones.
    NormWeight,
    /// BatchNorm / LayerNorm bias: zeros.
    NormBias,
    /// BatchNorm running mean (buffer): zeros.
    RunningMean,
    /// BatchNorm running variance (buffer): ones.
    RunningVar,
    /// BatchNorm `num_batches_tracked` (int64 0-d buffer): 0.
    NumBatchesTracked,
    /// NetVLAD `cluster_centers` `[D, clusters]`: randn / sqrt(D).
    ClusterCenters,
}

/// One entry of a state_dict: name, shape and kind.
#[derive(Clone, Debug, PartialEq)]
pub struct KeySpec {
    /// Full dotted name.
    pub name: String,
    /// Shape in PyTorch `size()` order (empty for 0-d).
    pub shape: Vec<usize>,
    /// Initialisation and role.
    pub kind: Kind,
}

impl KeySpec {
    fn new(name: String, shape: &[usize], kind: Kind) -> Self {
        KeySpec {
            name,
            shape: shape.to_vec(),
            kind,
        }
    }

    /// Number of scalars (1 for a 0-d tensor).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Receives gradients (not a buffer, not a frozen kernel point set).
    pub fn trainable(&self) -> bool {
        !self.is_buffer() && !matches!(self.kind, Kind::KernelPoints { .. })
    }

    /// A BatchNorm buffer rather than a Parameter.
    pub fn is_buffer(&self) -> bool {
        matches!(
            self.kind,
            Kind::RunningMean | Kind::RunningVar | Kind::NumBatchesTracked
        )
    }

    /// Stored as int64 (`num_batches_tracked`); every other tensor is float32.
    pub fn is_int(&self) -> bool {
        self.kind == Kind::NumBatchesTracked
    }
}

/// Appends keys under a common prefix.
struct Keys {
    out: Vec<KeySpec>,
}

impl Keys {
    fn push(&mut self, prefix: &str, leaf: &str, shape: &[usize], kind: Kind) {
        self.out
            .push(KeySpec::new(format!("{prefix}.{leaf}"), shape, kind));
    }

    /// `BatchNormBlock(c)` with BN: the doubled `batch_norm.batch_norm.*` names.
    fn batch_norm(&mut self, prefix: &str, c: usize) {
        let p = format!("{prefix}.batch_norm");
        self.push(&p, "weight", &[c], Kind::NormWeight);
        self.push(&p, "bias", &[c], Kind::NormBias);
        self.push(&p, "running_mean", &[c], Kind::RunningMean);
        self.push(&p, "running_var", &[c], Kind::RunningVar);
        self.push(&p, "num_batches_tracked", &[], Kind::NumBatchesTracked);
    }

    /// `UnaryBlock(cin -> cout)`: bias-free `mlp`, then BN (or just a zero bias without BN).
    fn unary(&mut self, prefix: &str, cin: usize, cout: usize, bn: bool) {
        self.push(prefix, "mlp.weight", &[cout, cin], Kind::LinearWeight);
        if bn {
            self.batch_norm(&format!("{prefix}.batch_norm"), cout);
        } else {
            self.push(prefix, "batch_norm.bias", &[cout], Kind::ZeroBias);
        }
    }

    /// A KPConv, rigid or deformable, in the reference's registration order.
    fn kpconv(
        &mut self,
        prefix: &str,
        k: usize,
        cin: usize,
        cout: usize,
        deformable: bool,
        radius: f32,
    ) {
        let points = Kind::KernelPoints { radius };
        self.push(prefix, "weights", &[k, cin, cout], Kind::KpconvWeights);
        if deformable {
            let offset_dim = 3 * k;
            self.push(prefix, "offset_bias", &[offset_dim], Kind::ZeroBias);
            self.push(prefix, "kernel_points", &[k, 3], points);
            let offset = format!("{prefix}.offset_conv");
            self.push(
                &offset,
                "weights",
                &[k, cin, offset_dim],
                Kind::KpconvWeights,
            );
            self.push(&offset, "kernel_points", &[k, 3], points);
        } else {
            self.push(prefix, "kernel_points", &[k, 3], points);
        }
    }

    fn encoder_block(&mut self, b: &EncoderBlock, k: usize) {
        let p = format!("encoder_blocks.{}", b.index);
        if b.kind == BlockKind::Simple {
            self.kpconv(
                &format!("{p}.KPConv"),
                k,
                b.conv_in,
                b.conv_out,
                b.deformable,
                b.radius,
            );
            self.batch_norm(&format!("{p}.batch_norm"), b.conv_out);
            return;
        }
        if b.has_unary1 {
            self.unary(&format!("{p}.unary1"), b.in_dim, b.conv_in, true);
        }
        self.kpconv(
            &format!("{p}.KPConv"),
            k,
            b.conv_in,
            b.conv_out,
            b.deformable,
            b.radius,
        );
        self.batch_norm(&format!("{p}.batch_norm_conv"), b.conv_out);
        self.unary(&format!("{p}.unary2"), b.conv_out, b.out_dim, true);
        if b.has_shortcut {
            self.unary(&format!("{p}.unary_shortcut"), b.in_dim, b.out_dim, true);
        }
    }

    /// nn.Linear with bias.
    fn linear(&mut self, prefix: &str, cin: usize, cout: usize) {
        self.push(prefix, "weight", &[cout, cin], Kind::LinearWeight);
        self.push(prefix, "bias", &[cout], Kind::LinearBias { fan_in: cin });
    }

    fn layer_norm(&mut self, prefix: &str, c: usize) {
        self.push(prefix, "weight", &[c], Kind::NormWeight);
        self.push(prefix, "bias", &[c], Kind::NormBias);
    }

    /// A transformer block (`TransformerEncoderBlock` or `nn.TransformerEncoderLayer`):
    /// self-attention over `d`, linear1 `d -> hidden`, linear2 `hidden -> out`, norm1 over `d`,
    /// norm2 over `out`.
    fn transformer(&mut self, prefix: &str, d: usize, hidden: usize, out: usize) {
        let attn = format!("{prefix}.self_attn");
        self.push(&attn, "in_proj_weight", &[3 * d, d], Kind::InProjWeight);
        self.push(&attn, "in_proj_bias", &[3 * d], Kind::ZeroBias);
        self.push(&attn, "out_proj.weight", &[d, d], Kind::LinearWeight);
        self.push(&attn, "out_proj.bias", &[d], Kind::ZeroBias);
        self.linear(&format!("{prefix}.linear1"), d, hidden);
        self.linear(&format!("{prefix}.linear2"), hidden, out);
        self.layer_norm(&format!("{prefix}.norm1"), d);
        self.layer_norm(&format!("{prefix}.norm2"), out);
    }

    /// NetVLAD (KEYS.md 2.2): its own parameter first, then FC_1 and FC_2.
    fn netvlad(&mut self, d: usize, clusters: usize, out: usize) {
        self.push(
            "vlad_layer",
            "cluster_centers",
            &[d, clusters],
            Kind::ClusterCenters,
        );
        self.linear("vlad_layer.FC_1", d, clusters);
        self.linear("vlad_layer.FC_2", d * clusters, out);
    }
}

/// The encoder's keys (`encoder_blocks.*`, 308 for `paper`): what the head needs of stage 1.
pub fn encoder_keys(cfg: &ModelConfig) -> Vec<KeySpec> {
    let mut keys = Keys { out: Vec::new() };
    for block in cfg.encoder_blocks() {
        keys.encoder_block(&block, cfg.kernel_points);
    }
    keys.out
}

/// The whole KP-FCNN's keys (336 for `paper`): encoder, decoder unaries, segmentation head.
pub fn kpfcnn_keys(cfg: &ModelConfig) -> Vec<KeySpec> {
    let mut keys = Keys {
        out: encoder_keys(cfg),
    };
    for u in cfg.decoder_unaries() {
        keys.unary(
            &format!("decoder_blocks.{}", u.index),
            u.in_dim,
            u.out_dim,
            true,
        );
    }
    let width = cfg.seg_head_in();
    keys.unary("head_mlp", width, cfg.first_features_dim, false);
    keys.unary("head_softmax", cfg.first_features_dim, cfg.classes, false);
    keys.out
}

/// The place-recognition head's keys: TransPRNet (53 for `paper`) or, without attention,
/// PRNet (`FC_2`, `FC_4` as BN-free unaries, then NetVLAD).
pub fn head_keys(cfg: &ModelConfig) -> Vec<KeySpec> {
    let [f2, f4, f5] = cfg.tap_widths();
    let d = cfg.head_width;
    let mut keys = Keys { out: Vec::new() };
    if cfg.attention {
        for (name, width) in [("TE_2", f2), ("TE_4", f4), ("TE_5", f5)] {
            keys.transformer(name, width, d, d);
        }
        keys.transformer("TE.layers.0", d, cfg.ff_width, d);
    } else {
        keys.unary("FC_2", f2, d, false);
        keys.unary("FC_4", f4, d, false);
    }
    keys.netvlad(d, cfg.clusters, cfg.descriptor_dim);
    keys.out
}

/// Every key of the whole model: KP-FCNN followed by the head.
pub fn model_keys(cfg: &ModelConfig) -> Vec<KeySpec> {
    let mut keys = kpfcnn_keys(cfg);
    keys.extend(head_keys(cfg));
    keys
}

/// Number of trainable scalars in `keys`.
pub fn trainable_params(keys: &[KeySpec]) -> usize {
    keys.iter()
        .filter(|k| k.trainable())
        .map(KeySpec::numel)
        .sum()
}

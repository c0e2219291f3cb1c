//! The attention-guided embedding head (SPEC.md 4, KEYS.md 2) on the device, forward and
//! backward, for one cloud (tokens = points) or a batch of clouds stacked along the tokens
//! ([`Head::forward_batch`]).
//!
//! With attention (TransPRNet): each tap `F2`, `F4`, `F5` (`[N_i, d_i]`) goes through its own
//! post-norm block `x = LN(x + Drop(MHA(x)))`, `y = LN(Drop(Linear(Drop(ReLU(Linear(x))))))`
//! (no residual around the width-changing feed-forward, [`Block::Tap`]); the three results are
//! concatenated along the tokens (`[N2 + N4 + N5, D]`) and pass one standard post-norm
//! transformer layer ([`Block::Layer`], residuals around both sub-layers); NetVLAD with its
//! final linear layer and L2 normalisation gives the `[1, descriptor_dim]` descriptor.
//!
//! Without attention (PRNet, the paper's ablation): `F2` and `F4` through Linear + bias +
//! LeakyReLU(0.1) to `D`, `F5` raw, concatenated, then the same NetVLAD.
//!
//! The head reads its weights from, and accumulates its gradients into, a [`DeviceParams`] that
//! holds [`head_keys`]. The forward returns the descriptor together with every intermediate the
//! backward needs ([`HeadForward`]); the backward *adds* the weight gradients of one cloud to the
//! parameters' gradient tensors, so a tuple of clouds sums its gradients between one
//! [`DeviceParams::zero_grads`] and one optimiser step.
//!
//! Dropout (training only): every dropout site draws its mask from a counter-based hash seeded
//! by [`dropout_seeds`] of the step's seed and the block, so the backward regenerates the masks
//! and a CPU reference can rebuild them.
//!
//! Batches: every step of the head but attention and NetVLAD's aggregation is row by row, so
//! a batch stacks each tap of all its clouds (`[sum_b N_i,b, d_i]`) and runs each kernel once
//! for all of them; attention and NetVLAD take the clouds' row counts as segments and never
//! mix clouds. Before the transformer layer the taps are regrouped cloud by cloud (copies,
//! `[F2_b; F4_b; F5_b]` for each cloud `b`), and the backward copies the gradient back.
//! A step then costs the same few hundred dispatches for one cloud or sixty, which is what
//! pays on lavapipe, where a dispatch costs about as much as the tiny head's work on a cloud.
//! In inference each cloud's descriptor is bit for bit the one it gets alone; in training the
//! dropout masks of a cloud depend on its place in the batch.

use crate::gpu::{DType, Recorder, Tensor};
use crate::model::{head_keys, DeviceParams, KeySpec, ModelConfig};
use crate::ops::activation::{self, Dropout};
use crate::ops::attention::{mha_backward_segments, mha_forward_segments, AttnDropout};
use crate::ops::attention::{MhaCache, MhaGradients, MhaOptions, MhaWeights};
use crate::ops::matmul::{self, MatmulSpec, Trans};
use crate::ops::netvlad::NetVladGradients;
use crate::ops::netvlad::NetVladWeights;
use crate::ops::netvlad::{netvlad_backward, netvlad_forward_segments, NetVladCache};
use crate::ops::norm::{layer_norm_backward, layer_norm_forward, NormGradients};
use crate::{Error, Result};

/// Inference (dropout off) or training (dropout on, masks from `seed`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Every dropout is the identity.
    Eval,
    /// Dropout with the configured probability; draw a fresh seed per cloud and step.
    Train {
        /// Seed of every dropout mask of this forward.
        seed: u32,
    },
}

/// The two kinds of post-norm block of the head.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Block {
    /// The per-tap `TransformerEncoderBlock`: no residual around the feed-forward.
    Tap,
    /// `nn.TransformerEncoderLayer`: residuals around both sub-layers.
    Layer,
}

/// The seeds of one block's four dropout sites.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DropoutSeeds {
    /// On the attention weights ([`AttnDropout`]).
    pub attn: u32,
    /// On the attention output, before the residual ([`Dropout`]).
    pub attn_out: u32,
    /// After the ReLU.
    pub hidden: u32,
    /// On the second linear layer's output.
    pub ff_out: u32,
}

/// Wellons' lowbias32 mixer: independent-looking seeds from (seed, block, site).
fn mix32(v: u32) -> u32 {
    let mut x = v;
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}

/// The dropout seeds of block `block` (0 `TE_2`, 1 `TE_4`, 2 `TE_5`, 3 `TE.layers.0`) under the
/// forward seed `seed`.
pub fn dropout_seeds(seed: u32, block: usize) -> DropoutSeeds {
    let site = |s: u32| mix32(mix32(seed) ^ mix32((block as u32) * 4 + s + 1));
    DropoutSeeds {
        attn: site(0),
        attn_out: site(1),
        hidden: site(2),
        ff_out: site(3),
    }
}

/// Key prefixes of the attention variant's blocks, in [`dropout_seeds`] block order.
pub const BLOCK_PREFIXES: [&str; 4] = ["TE_2", "TE_4", "TE_5", "TE.layers.0"];

/// The head of one model configuration.
#[derive(Clone, Debug)]
pub struct Head {
    cfg: ModelConfig,
}

/// What one forward produced: the descriptors and what the backward needs.
#[derive(Debug)]
pub struct HeadForward {
    /// The L2-normalised descriptors, `[B, descriptor_dim]` (`B` = 1 for [`Head::forward`]).
    pub descriptor: Tensor,
    /// The batch's parts, in cloud order ([`Head::parts`]): one unless the batch's widest
    /// tensor would not fit one storage binding.
    parts: Vec<Part>,
}

/// The forward of consecutive clouds of a batch that fit one binding.
#[derive(Debug)]
struct Part {
    /// First cloud and number of clouds.
    clouds: (usize, usize),
    /// The part's descriptors, `[clouds, descriptor_dim]` (the batch's own tensor when the
    /// batch is one part).
    descriptor: Tensor,
    /// NetVLAD's input tokens, cloud after cloud, each cloud's `[N2; N4; N5]`.
    tokens: Tensor,
    netvlad: NetVladCache,
    body: Body,
    layout: Layout,
}

impl HeadForward {
    /// NetVLAD's input tokens (`[tokens, head_width]` each), cloud after cloud, each cloud's
    /// `[N2; N4; N5]`: one tensor per part of the batch, whose rows in order are every token.
    pub fn tokens(&self) -> Vec<&Tensor> {
        self.parts.iter().map(|p| &p.tokens).collect()
    }
}

/// The variant-specific part of a forward.
#[derive(Debug)]
enum Body {
    Attention(Box<AttentionCache>),
    Plain {
        taps: [Tensor; 2],
        outputs: [Tensor; 2],
    },
}

/// The attention variant's intermediates (boxed: far larger than the plain variant's).
#[derive(Debug)]
struct AttentionCache {
    taps: [BlockCache; 3],
    layer: BlockCache,
}

/// Where a batch's rows are: each tap's rows per cloud, and the copies between the taps
/// (`[all F2]`, `[all F4]`, `[all F5]`) and the cloud-major tokens (`[F2_b; F4_b; F5_b]` for
/// each cloud `b`).
#[derive(Debug)]
struct Layout {
    /// Rows of each tap, per cloud.
    rows: [Vec<usize>; 3],
    /// Tokens per cloud (`N2 + N4 + N5`).
    tokens: Vec<usize>,
}

impl Layout {
    fn new(rows: &[[usize; 3]]) -> Layout {
        Layout {
            rows: std::array::from_fn(|i| rows.iter().map(|r| r[i]).collect()),
            tokens: rows.iter().map(|r| r.iter().sum()).collect(),
        }
    }

    /// Rows of tap `i` over the whole batch.
    fn tap_total(&self, i: usize) -> usize {
        self.rows[i].iter().sum()
    }

    /// Every run of rows that moves between the two orders: `(tap, first row in the tap,
    /// first row in the tokens, rows)`, one per tap and cloud.
    fn runs(&self) -> Vec<(usize, usize, usize, usize)> {
        let mut runs = Vec::with_capacity(3 * self.tokens.len());
        let mut tap_at = [0usize; 3];
        let mut token_at = 0;
        for b in 0..self.tokens.len() {
            for (i, at) in tap_at.iter_mut().enumerate() {
                let n = self.rows[i][b];
                runs.push((i, *at, token_at, n));
                *at += n;
                token_at += n;
            }
        }
        runs
    }

    /// The taps' outputs (`[N_i, C]` each) regrouped cloud by cloud into `[sum N_i, C]`: one
    /// copy per tap and cloud (transfer commands, not dispatches).
    fn to_clouds(&self, r: &mut Recorder<'_>, parts: [&Tensor; 3]) -> Result<Tensor> {
        let c = parts[0].shape()[1];
        let total: usize = self.tokens.iter().sum();
        let y = r.gpu().empty(&[total, c], DType::F32)?;
        for (i, from, to, n) in self.runs() {
            r.copy(parts[i], from * c, &y, to * c, n * c)?;
        }
        Ok(y)
    }

    /// Cloud-major rows (`[sum N_i, C]`) back into one tensor per tap.
    fn to_taps(&self, r: &mut Recorder<'_>, x: &Tensor) -> Result<[Tensor; 3]> {
        let c = x.shape()[1];
        let gpu = r.gpu();
        let taps = [
            gpu.empty(&[self.tap_total(0), c], DType::F32)?,
            gpu.empty(&[self.tap_total(1), c], DType::F32)?,
            gpu.empty(&[self.tap_total(2), c], DType::F32)?,
        ];
        for (i, to, from, n) in self.runs() {
            r.copy(x, from * c, &taps[i], to * c, n * c)?;
        }
        Ok(taps)
    }
}

/// A block's weights (or, with [`Slot::Grad`], its gradients), shaped as PyTorch's.
struct BlockParams {
    attn: MhaWeights,
    norm1: [Tensor; 2],
    linear1: [Tensor; 2],
    linear2: [Tensor; 2],
    norm2: [Tensor; 2],
    d_hidden: usize,
    d_out: usize,
}

/// Intermediates of one block forward.
#[derive(Debug)]
struct BlockCache {
    x: Tensor,
    mha: MhaCache,
    r1: Tensor,
    ln1: Tensor,
    x1: Tensor,
    pre: Tensor,
    hidden: Tensor,
    r2: Tensor,
    ln2: Tensor,
    kind: Block,
    drop: Option<(f32, DropoutSeeds)>,
}

/// Which tensor of a parameter to read.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Slot {
    Value,
    Grad,
}

/// The tensor `name` of `params` in its PyTorch shape.
fn tensor(params: &DeviceParams, name: &str, slot: Slot) -> Result<Tensor> {
    let p = params.param(name)?;
    let t = match slot {
        Slot::Value => &p.value,
        Slot::Grad => params.grad(name)?,
    };
    t.reshape(&p.shape)
}

fn pair(params: &DeviceParams, prefix: &str, slot: Slot) -> Result<[Tensor; 2]> {
    Ok([
        tensor(params, &format!("{prefix}.weight"), slot)?,
        tensor(params, &format!("{prefix}.bias"), slot)?,
    ])
}

fn block_params(
    params: &DeviceParams,
    prefix: &str,
    heads: usize,
    slot: Slot,
) -> Result<BlockParams> {
    let attn = |leaf: &str| tensor(params, &format!("{prefix}.self_attn.{leaf}"), slot);
    let in_proj_weight = attn("in_proj_weight")?;
    let d = in_proj_weight.shape()[1];
    let linear2 = pair(params, &format!("{prefix}.linear2"), slot)?;
    let (d_out, d_hidden) = (linear2[0].shape()[0], linear2[0].shape()[1]);
    Ok(BlockParams {
        attn: MhaWeights {
            d,
            heads,
            in_proj_weight,
            in_proj_bias: attn("in_proj_bias")?,
            out_proj_weight: attn("out_proj.weight")?,
            out_proj_bias: attn("out_proj.bias")?,
        },
        norm1: pair(params, &format!("{prefix}.norm1"), slot)?,
        linear1: pair(params, &format!("{prefix}.linear1"), slot)?,
        linear2,
        norm2: pair(params, &format!("{prefix}.norm2"), slot)?,
        d_hidden,
        d_out,
    })
}

fn netvlad_params(params: &DeviceParams, cfg: &ModelConfig, slot: Slot) -> Result<NetVladWeights> {
    let t = |leaf: &str| tensor(params, &format!("vlad_layer.{leaf}"), slot);
    Ok(NetVladWeights {
        dim: cfg.head_width,
        clusters: cfg.clusters,
        out_dim: cfg.descriptor_dim,
        cluster_centers: t("cluster_centers")?,
        fc1_weight: t("FC_1.weight")?,
        fc1_bias: t("FC_1.bias")?,
        fc2_weight: t("FC_2.weight")?,
        fc2_bias: t("FC_2.bias")?,
    })
}

/// `dL/dx` (overwritten, or added with `dx_beta` 1) and the accumulated weight gradients of
/// `y = x W^T + b`.
fn linear_backward(
    r: &mut Recorder<'_>,
    (x, w, dy): (&Tensor, &Tensor, &Tensor),
    dx: Option<(&Tensor, f32)>,
    dw: &Tensor,
    db: &Tensor,
) -> Result<()> {
    if let Some((dx, beta)) = dx {
        let spec = MatmulSpec {
            beta,
            ..MatmulSpec::default()
        };
        matmul::matmul(r, dy, w, dx, spec)?;
    }
    let spec = MatmulSpec {
        ta: Trans::Yes,
        beta: 1.0,
        ..MatmulSpec::default()
    };
    matmul::matmul(r, dy, x, dw, spec)?;
    matmul::column_sums(r, dy, db, 1.0)
}

fn mha_options(drop: Option<(f32, DropoutSeeds)>) -> MhaOptions {
    MhaOptions {
        dropout: drop.map(|(p, s)| AttnDropout { p, seed: s.attn }),
        ..MhaOptions::default()
    }
}

fn maybe_dropout(r: &mut Recorder<'_>, t: &Tensor, p: f32, seed: Option<u32>) -> Result<()> {
    match seed {
        Some(seed) => activation::dropout_inplace(r, t, Dropout { seed, p }),
        None => Ok(()),
    }
}

/// Dropout of `dy` into a fresh tensor, or `dy` itself without dropout.
fn dropped_copy(r: &mut Recorder<'_>, dy: &Tensor, p: f32, seed: Option<u32>) -> Result<Tensor> {
    match seed {
        Some(seed) => {
            let out = r.gpu().empty(dy.shape(), DType::F32)?;
            activation::dropout(r, dy, &out, Dropout { seed, p })?;
            Ok(out)
        }
        None => Ok(dy.clone()),
    }
}

fn block_forward(
    r: &mut Recorder<'_>,
    w: &BlockParams,
    (kind, segments): (Block, &[usize]),
    x: &Tensor,
    drop: Option<(f32, DropoutSeeds)>,
) -> Result<(Tensor, BlockCache)> {
    let gpu = r.gpu();
    let n = x.shape()[0];
    let d = w.attn.d;
    let p = drop.map_or(0.0, |(p, _)| p);
    let seeds = drop.map(|(_, s)| s);
    let att = gpu.empty(&[n, d], DType::F32)?;
    let mha = mha_forward_segments(r, &w.attn, x, segments, &att, &mha_options(drop))?;
    maybe_dropout(r, &att, p, seeds.map(|s| s.attn_out))?;
    let r1 = gpu.empty(&[n, d], DType::F32)?;
    activation::add(r, x, &att, &r1)?;
    let x1 = gpu.empty(&[n, d], DType::F32)?;
    let ln1 = layer_norm_forward(r, &r1, &w.norm1[0], &w.norm1[1], &x1)?;
    let pre = gpu.empty(&[n, w.d_hidden], DType::F32)?;
    matmul::linear_forward(r, &x1, &w.linear1[0], Some(&w.linear1[1]), &pre)?;
    let hidden = gpu.empty(&[n, w.d_hidden], DType::F32)?;
    activation::relu(r, &pre, &hidden)?;
    maybe_dropout(r, &hidden, p, seeds.map(|s| s.hidden))?;
    let r2 = gpu.empty(&[n, w.d_out], DType::F32)?;
    matmul::linear_forward(r, &hidden, &w.linear2[0], Some(&w.linear2[1]), &r2)?;
    maybe_dropout(r, &r2, p, seeds.map(|s| s.ff_out))?;
    if kind == Block::Layer {
        activation::add_inplace(r, &x1, &r2)?;
    }
    let y = gpu.empty(&[n, w.d_out], DType::F32)?;
    let ln2 = layer_norm_forward(r, &r2, &w.norm2[0], &w.norm2[1], &y)?;
    let cache = BlockCache {
        x: x.clone(),
        mha,
        r1,
        ln1,
        x1,
        pre,
        hidden,
        r2,
        ln2,
        kind,
        drop,
    };
    Ok((y, cache))
}

/// Block backward from `dy`: accumulates the weight gradients into `g`; returns `dL/dx` when
/// `want_dx`.
fn block_backward(
    r: &mut Recorder<'_>,
    (w, g): (&BlockParams, &BlockParams),
    (c, segments): (&BlockCache, &[usize]),
    dy: &Tensor,
    want_dx: bool,
) -> Result<Option<Tensor>> {
    let gpu = r.gpu();
    let n = c.x.shape()[0];
    let d = w.attn.d;
    let p = c.drop.map_or(0.0, |(p, _)| p);
    let seeds = c.drop.map(|(_, s)| s);
    let dr2 = gpu.empty(&[n, w.d_out], DType::F32)?;
    let norm2 = NormGradients {
        dx: Some(&dr2),
        dweight: &g.norm2[0],
        dbias: &g.norm2[1],
        accumulate: true,
    };
    layer_norm_backward(r, &c.r2, dy, &w.norm2[0], &c.ln2, &norm2)?;
    let dff = dropped_copy(r, &dr2, p, seeds.map(|s| s.ff_out))?;
    let dhidden = gpu.empty(&[n, w.d_hidden], DType::F32)?;
    linear_backward(
        r,
        (&c.hidden, &w.linear2[0], &dff),
        Some((&dhidden, 0.0)),
        &g.linear2[0],
        &g.linear2[1],
    )?;
    maybe_dropout(r, &dhidden, p, seeds.map(|s| s.hidden))?;
    activation::activation_backward_inplace(r, &c.pre, &dhidden, 0.0)?;
    // The layer's residual: dx1 starts as the gradient that bypassed the feed-forward.
    let dx1 = gpu.empty(&[n, d], DType::F32)?;
    let beta = if c.kind == Block::Layer {
        r.copy(&dr2, 0, &dx1, 0, dr2.len())?;
        1.0
    } else {
        0.0
    };
    linear_backward(
        r,
        (&c.x1, &w.linear1[0], &dhidden),
        Some((&dx1, beta)),
        &g.linear1[0],
        &g.linear1[1],
    )?;
    let dr1 = gpu.empty(&[n, d], DType::F32)?;
    let norm1 = NormGradients {
        dx: Some(&dr1),
        dweight: &g.norm1[0],
        dbias: &g.norm1[1],
        accumulate: true,
    };
    layer_norm_backward(r, &c.r1, &dx1, &w.norm1[0], &c.ln1, &norm1)?;
    let datt = dropped_copy(r, &dr1, p, seeds.map(|s| s.attn_out))?;
    // The attention's residual: dx starts as dr1 and the attention's dx is added to it.
    let dx = if want_dx {
        let dx = gpu.empty(&[n, d], DType::F32)?;
        r.copy(&dr1, 0, &dx, 0, dr1.len())?;
        Some(dx)
    } else {
        None
    };
    let grads = MhaGradients {
        dx: dx.as_ref(),
        weights: &g.attn,
        accumulate: true,
    };
    mha_backward_segments(
        r,
        &w.attn,
        &c.x,
        segments,
        &c.mha,
        &datt,
        &grads,
        &mha_options(c.drop),
    )?;
    Ok(dx)
}

impl Head {
    /// The head of `cfg` (checked with [`ModelConfig::validate`]).
    pub fn new(cfg: &ModelConfig) -> Result<Head> {
        cfg.validate()?;
        Ok(Head { cfg: cfg.clone() })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The parameter names and shapes the head reads ([`head_keys`]).
    pub fn keys(&self) -> Vec<KeySpec> {
        head_keys(&self.cfg)
    }

    /// Checks the taps' shapes: tap `i` is `[N_i, w_i]` f32 with `N_i` the sum of the clouds'
    /// rows (each above 0) and `w_i` the widths of [`ModelConfig::tap_widths`].
    fn check_taps(&self, taps: [&Tensor; 3], rows: &[[usize; 3]]) -> Result<()> {
        if rows.is_empty() {
            return Err(Error::Invalid("head: a batch of no clouds".into()));
        }
        let widths = self.cfg.tap_widths();
        for (i, (t, w)) in taps.iter().zip(widths).enumerate() {
            let n: usize = rows.iter().map(|r| r[i]).sum();
            let empty = rows.iter().any(|r| r[i] == 0);
            match t.shape() {
                &[m, c] if m == n && c == w && !empty && t.dtype() == DType::F32 => {}
                s => {
                    return Err(Error::Invalid(format!(
                        "head: tap {} is {s:?} {:?}, expected [{n}, {w}] f32 of {} clouds \
                         with rows in each",
                        ["F2", "F4", "F5"][i],
                        t.dtype(),
                        rows.len()
                    )))
                }
            }
        }
        Ok(())
    }

    /// Record the forward of one cloud's taps `[F2, F4, F5]`.
    pub fn forward(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        taps: [&Tensor; 3],
        mode: Mode,
    ) -> Result<HeadForward> {
        let rows = taps.map(|t| t.shape().first().copied().unwrap_or(0));
        self.forward_batch(r, params, taps, &[rows], mode)
    }

    /// Bytes per token of the head's widest tensor: the transformer layer's packed Q, K, V
    /// (`3 D`) or its feed-forward hidden rows, or NetVLAD's `D`-wide tokens without attention.
    fn token_bytes(&self) -> usize {
        let c = &self.cfg;
        4 * if c.attention {
            (3 * c.head_width).max(c.ff_width)
        } else {
            c.head_width
        }
    }

    /// How a batch of clouds with `rows` splits into consecutive parts whose widest tensor fits
    /// `limit` bytes (a device's storage-binding limit): `(first cloud, clouds)` each, greedily.
    /// A cloud too large alone is a part of its own (its kernels then report the binding).
    pub fn parts(&self, rows: &[[usize; 3]], limit: u64) -> Vec<(usize, usize)> {
        let per = self.token_bytes() as u64;
        let mut parts: Vec<(usize, usize)> = Vec::new();
        let mut used = 0u64;
        for (b, r) in rows.iter().enumerate() {
            let bytes = per * r.iter().sum::<usize>() as u64;
            match parts.last_mut() {
                Some(p) if used + bytes <= limit => {
                    p.1 += 1;
                    used += bytes;
                }
                _ => {
                    parts.push((b, 1));
                    used = bytes;
                }
            }
        }
        parts
    }

    /// Record the forward of a batch: tap `i` holds every cloud's rows of `F_i`, cloud after
    /// cloud, `rows[b]` the row counts of cloud `b`'s three taps. The descriptors come out as
    /// `[B, descriptor_dim]`; in [`Mode::Eval`] each is bit for bit the cloud's
    /// [`Head::forward`]. A batch whose widest tensor would pass the device's storage-binding
    /// limit (ten clouds of 9,000 points in the `paper` preset) runs as consecutive parts
    /// ([`Head::parts`]), each from copies of its rows of the taps; in training part `k > 0`
    /// draws its dropout masks from a seed of its own.
    pub fn forward_batch(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        taps: [&Tensor; 3],
        rows: &[[usize; 3]],
        mode: Mode,
    ) -> Result<HeadForward> {
        self.check_taps(taps, rows)?;
        let gpu = r.gpu();
        let split = self.parts(rows, gpu.caps().max_storage_binding);
        if let [whole] = split[..] {
            let part = self.forward_part(r, params, taps, rows, mode, whole)?;
            return Ok(HeadForward {
                descriptor: part.descriptor.clone(),
                parts: vec![part],
            });
        }
        let dim = self.cfg.descriptor_dim;
        let descriptor = gpu.empty(&[rows.len(), dim], DType::F32)?;
        let mut parts = Vec::with_capacity(split.len());
        let mut at = [0usize; 3];
        for (k, &(first, count)) in split.iter().enumerate() {
            let part_rows = &rows[first..first + count];
            let mut own = Vec::with_capacity(3);
            for (i, t) in taps.iter().enumerate() {
                let n: usize = part_rows.iter().map(|r| r[i]).sum();
                let w = t.shape()[1];
                let x = gpu.empty(&[n, w], DType::F32)?;
                r.copy(t, at[i] * w, &x, 0, n * w)?;
                at[i] += n;
                own.push(x);
            }
            let mode = match mode {
                Mode::Train { seed } if k > 0 => Mode::Train {
                    seed: mix32(seed ^ mix32(k as u32)),
                },
                m => m,
            };
            let part = self.forward_part(
                r,
                params,
                [&own[0], &own[1], &own[2]],
                part_rows,
                mode,
                (first, count),
            )?;
            r.copy(&part.descriptor, 0, &descriptor, first * dim, count * dim)?;
            parts.push(part);
        }
        Ok(HeadForward { descriptor, parts })
    }

    /// The forward of one part: `taps` and `rows` hold only its clouds.
    fn forward_part(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        taps: [&Tensor; 3],
        rows: &[[usize; 3]],
        mode: Mode,
        clouds: (usize, usize),
    ) -> Result<Part> {
        let gpu = r.gpu();
        let layout = Layout::new(rows);
        let (body, tokens) = if self.cfg.attention {
            self.attention_forward(r, params, taps, mode, &layout)?
        } else {
            self.plain_forward(r, params, taps, &layout)?
        };
        let nv = netvlad_params(params, &self.cfg, Slot::Value)?;
        let descriptor = gpu.empty(&[rows.len(), self.cfg.descriptor_dim], DType::F32)?;
        let netvlad = netvlad_forward_segments(r, &nv, &tokens, &layout.tokens, &descriptor, None)?;
        Ok(Part {
            clouds,
            descriptor,
            tokens,
            netvlad,
            body,
            layout,
        })
    }

    fn attention_forward(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        taps: [&Tensor; 3],
        mode: Mode,
        layout: &Layout,
    ) -> Result<(Body, Tensor)> {
        let drop = |block: usize| match mode {
            Mode::Eval => None,
            Mode::Train { seed } => Some((self.cfg.dropout, dropout_seeds(seed, block))),
        };
        let mut outs = Vec::with_capacity(3);
        let mut caches = Vec::with_capacity(3);
        for (i, x) in taps.iter().enumerate() {
            let w = block_params(params, BLOCK_PREFIXES[i], self.cfg.heads, Slot::Value)?;
            let (y, c) = block_forward(r, &w, (Block::Tap, &layout.rows[i]), x, drop(i))?;
            outs.push(y);
            caches.push(c);
        }
        let concat = layout.to_clouds(r, [&outs[0], &outs[1], &outs[2]])?;
        let w = block_params(params, BLOCK_PREFIXES[3], self.cfg.heads, Slot::Value)?;
        let (tokens, layer) =
            block_forward(r, &w, (Block::Layer, &layout.tokens), &concat, drop(3))?;
        let taps: [BlockCache; 3] = caches
            .try_into()
            .map_err(|_| Error::Invalid("head: three tap blocks expected".into()))?;
        let body = Body::Attention(Box::new(AttentionCache { taps, layer }));
        Ok((body, tokens))
    }

    fn plain_forward(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        taps: [&Tensor; 3],
        layout: &Layout,
    ) -> Result<(Body, Tensor)> {
        let gpu = r.gpu();
        let d = self.cfg.head_width;
        let mut outputs = Vec::with_capacity(2);
        for (x, prefix) in taps[..2].iter().zip(["FC_2", "FC_4"]) {
            let w = tensor(params, &format!("{prefix}.mlp.weight"), Slot::Value)?;
            let b = tensor(params, &format!("{prefix}.batch_norm.bias"), Slot::Value)?;
            let y = gpu.empty(&[x.shape()[0], d], DType::F32)?;
            matmul::linear_forward(r, x, &w, Some(&b), &y)?;
            activation::leaky_relu_inplace(r, &y, self.cfg.leaky_slope)?;
            outputs.push(y);
        }
        let tokens = layout.to_clouds(r, [&outputs[0], &outputs[1], taps[2]])?;
        let body = Body::Plain {
            taps: [taps[0].clone(), taps[1].clone()],
            outputs: [outputs[0].clone(), outputs[1].clone()],
        };
        Ok((body, tokens))
    }

    /// Record the backward of one forward from `d_descriptor` (`dL/d descriptor`, `[B, O]`, one
    /// row per cloud of the forward): ADDS every weight gradient, summed over the clouds, to
    /// `params`' gradients (the taps get none: the encoder is frozen). `params` must be the
    /// forward's.
    pub fn backward(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        fwd: &HeadForward,
        d_descriptor: &Tensor,
    ) -> Result<()> {
        let dim = self.cfg.descriptor_dim;
        let b: usize = fwd.parts.iter().map(|p| p.clouds.1).sum();
        if d_descriptor.shape() != [b, dim] {
            return Err(Error::Invalid(format!(
                "head: a descriptor gradient of shape {:?} for a forward of {b} clouds",
                d_descriptor.shape()
            )));
        }
        if let [part] = &fwd.parts[..] {
            return self.backward_part(r, params, part, d_descriptor);
        }
        for part in &fwd.parts {
            let (first, count) = part.clouds;
            let d = r.gpu().empty(&[count, dim], DType::F32)?;
            r.copy(d_descriptor, first * dim, &d, 0, count * dim)?;
            self.backward_part(r, params, part, &d)?;
        }
        Ok(())
    }

    /// The backward of one part from its clouds' rows of the descriptor gradient.
    fn backward_part(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        fwd: &Part,
        d_descriptor: &Tensor,
    ) -> Result<()> {
        let gpu = r.gpu();
        let nv = netvlad_params(params, &self.cfg, Slot::Value)?;
        let nvg = netvlad_params(params, &self.cfg, Slot::Grad)?;
        // NetVLAD accumulates into dx as well: start from zeros.
        let dtokens = gpu.zeros(fwd.tokens.shape(), DType::F32)?;
        let grads = NetVladGradients {
            dx: Some(&dtokens),
            weights: &nvg,
            accumulate: true,
        };
        netvlad_backward(
            r,
            &nv,
            &fwd.tokens,
            &fwd.netvlad,
            d_descriptor,
            &grads,
            None,
        )?;
        match &fwd.body {
            Body::Attention(c) => {
                self.attention_backward(r, params, (&c.taps, &c.layer), &fwd.layout, &dtokens)
            }
            Body::Plain { taps, outputs } => {
                self.plain_backward(r, params, (taps, outputs), &fwd.layout, &dtokens)
            }
        }
    }

    fn attention_backward(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        (taps, layer): (&[BlockCache; 3], &BlockCache),
        layout: &Layout,
        dtokens: &Tensor,
    ) -> Result<()> {
        let heads = self.cfg.heads;
        let w = block_params(params, BLOCK_PREFIXES[3], heads, Slot::Value)?;
        let g = block_params(params, BLOCK_PREFIXES[3], heads, Slot::Grad)?;
        let dconcat = block_backward(r, (&w, &g), (layer, &layout.tokens), dtokens, true)?
            .ok_or_else(|| Error::Invalid("head: the layer returned no input gradient".into()))?;
        let dys = layout.to_taps(r, &dconcat)?;
        for (i, (c, dy)) in taps.iter().zip(&dys).enumerate() {
            let w = block_params(params, BLOCK_PREFIXES[i], heads, Slot::Value)?;
            let g = block_params(params, BLOCK_PREFIXES[i], heads, Slot::Grad)?;
            block_backward(r, (&w, &g), (c, &layout.rows[i]), dy, false)?;
        }
        Ok(())
    }

    fn plain_backward(
        &self,
        r: &mut Recorder<'_>,
        params: &DeviceParams,
        (taps, outputs): (&[Tensor; 2], &[Tensor; 2]),
        layout: &Layout,
        dtokens: &Tensor,
    ) -> Result<()> {
        let dys = layout.to_taps(r, dtokens)?;
        for (i, (prefix, dy)) in ["FC_2", "FC_4"].iter().zip(&dys).enumerate() {
            // LeakyReLU with a positive slope: the output has the input's sign.
            activation::activation_backward_inplace(r, &outputs[i], dy, self.cfg.leaky_slope)?;
            let w = tensor(params, &format!("{prefix}.mlp.weight"), Slot::Value)?;
            let dw = tensor(params, &format!("{prefix}.mlp.weight"), Slot::Grad)?;
            let db = tensor(params, &format!("{prefix}.batch_norm.bias"), Slot::Grad)?;
            linear_backward(r, (&taps[i], &w, dy), None, &dw, &db)?;
        }
        Ok(())
    }
}

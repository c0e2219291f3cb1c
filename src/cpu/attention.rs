//! Multi-head self-attention and the head's two post-norm blocks, forward and backward (f64
//! reference; SPEC.md 4, KEYS.md 2.3).
//!
//! Conventions (PyTorch's `nn.MultiheadAttention`, unbatched, one cloud: `X` is `[N, d]`):
//! - `P = X in_proj_weight^T + in_proj_bias` (`[N, 3d]`), columns `[0, d)` are Q, `[d, 2d)` K,
//!   `[2d, 3d)` V; head `h` of `H` uses the contiguous channels `[h d/H, (h+1) d/H)`;
//! - `A_h = softmax_keys(Q_h K_h^T / sqrt(d/H))`, optionally times a dropout scale mask
//!   `[H, N, N]` (training only); `O = [A_0 V_0 | ... ]`; `out = O out_proj_weight^T + bias`;
//! - the forward never stores an `N x N` matrix: the backward recomputes each score row.
//!
//! Blocks (all dropouts are explicit scale masks, `None` in inference):
//! - [`FeedForward::NoResidual`], the per-tap `TransformerEncoderBlock`:
//!   `x1 = LN1(x + Drop(MHA(x)))`, `y = LN2(Drop(linear2(Drop(ReLU(linear1(x1))))))`;
//! - [`FeedForward::Residual`], `nn.TransformerEncoderLayer` (post-norm):
//!   `x1 = LN1(x + Drop(MHA(x)))`, `y = LN2(x1 + Drop(linear2(Drop(ReLU(linear1(x1))))))`.

// Index loops mirror the formulas the kernels implement.
#![allow(clippy::needless_range_loop)]

use super::activation::{dropout_bwd, dropout_fwd, relu_bwd, relu_fwd};
use super::linear::{linear_bwd, linear_fwd};
use super::norm::{layer_norm_bwd, layer_norm_fwd, NormStats};

/// Number of attention heads everywhere in the head.
pub const HEADS: usize = 4;

/// Weights of one `nn.MultiheadAttention` (PyTorch layouts).
#[derive(Clone, Debug, PartialEq)]
pub struct MhaWeights {
    /// Model width `d`.
    pub d: usize,
    /// Number of heads (divides `d`).
    pub heads: usize,
    /// `[3d, d]`, rows Q, K, V.
    pub in_proj_weight: Vec<f64>,
    /// `[3d]`.
    pub in_proj_bias: Vec<f64>,
    /// `[d, d]`.
    pub out_proj_weight: Vec<f64>,
    /// `[d]`.
    pub out_proj_bias: Vec<f64>,
}

impl MhaWeights {
    /// All-zero weights (also the shape of the gradients).
    ///
    /// # Panics
    /// If `heads` does not divide `d`.
    pub fn zeros(d: usize, heads: usize) -> Self {
        assert!(
            heads > 0 && d.is_multiple_of(heads),
            "mha: {heads} heads do not divide width {d}"
        );
        MhaWeights {
            d,
            heads,
            in_proj_weight: vec![0.0; 3 * d * d],
            in_proj_bias: vec![0.0; 3 * d],
            out_proj_weight: vec![0.0; d * d],
            out_proj_bias: vec![0.0; d],
        }
    }

    /// The tensors with their PyTorch names (relative to the module), for loading and checks.
    pub fn tensors_mut(&mut self) -> Vec<(&'static str, &mut Vec<f64>)> {
        vec![
            ("in_proj_weight", &mut self.in_proj_weight),
            ("in_proj_bias", &mut self.in_proj_bias),
            ("out_proj.weight", &mut self.out_proj_weight),
            ("out_proj.bias", &mut self.out_proj_bias),
        ]
    }
}

/// What the attention backward needs from its forward.
#[derive(Clone, Debug, PartialEq)]
pub struct MhaCache {
    /// The packed projection `P = [Q | K | V]`, `[N, 3d]`.
    pub qkv: Vec<f64>,
    /// The concatenated head outputs `O`, `[N, d]`.
    pub heads_out: Vec<f64>,
}

/// Self-attention forward (`Q = K = V = X`, `x` is `[n, d]`). `attn_mask` is an optional
/// dropout scale mask on the attention weights, `[heads, n, n]`.
pub fn mha_fwd(
    w: &MhaWeights,
    x: &[f64],
    n: usize,
    attn_mask: Option<&[f64]>,
) -> (Vec<f64>, MhaCache) {
    let d = w.d;
    assert_eq!(x.len(), n * d, "mha: x must be [{n}, {d}]");
    if let Some(m) = attn_mask {
        assert_eq!(
            m.len(),
            w.heads * n * n,
            "mha: attention mask must be [heads, n, n]"
        );
    }
    let qkv = linear_fwd(x, n, &w.in_proj_weight, Some(&w.in_proj_bias), d, 3 * d);
    let view = Qkv::new(&qkv, n, d, w.heads);
    let hd = view.hd;
    let mut heads_out = vec![0.0; n * d];
    let mut row = vec![0.0; n];
    for h in 0..w.heads {
        for i in 0..n {
            view.softmax_row(h, i, &mut row);
            if let Some(m) = attn_mask {
                row.iter_mut()
                    .zip(view.mask_row(m, h, i))
                    .for_each(|(a, s)| *a *= s);
            }
            let oi = &mut heads_out[i * d + h * hd..][..hd];
            for j in 0..n {
                for (acc, v) in oi.iter_mut().zip(view.v(j, h)) {
                    *acc += row[j] * v;
                }
            }
        }
    }
    let y = linear_fwd(
        &heads_out,
        n,
        &w.out_proj_weight,
        Some(&w.out_proj_bias),
        d,
        d,
    );
    (y, MhaCache { qkv, heads_out })
}

/// Read-only view of the packed projection `[N, 3d]` by head.
struct Qkv<'a> {
    data: &'a [f64],
    n: usize,
    d: usize,
    hd: usize,
}

impl<'a> Qkv<'a> {
    fn new(data: &'a [f64], n: usize, d: usize, heads: usize) -> Self {
        Qkv {
            data,
            n,
            d,
            hd: d / heads,
        }
    }

    fn q(&self, i: usize, h: usize) -> &'a [f64] {
        &self.data[i * 3 * self.d + h * self.hd..][..self.hd]
    }

    fn k(&self, j: usize, h: usize) -> &'a [f64] {
        &self.data[j * 3 * self.d + self.d + h * self.hd..][..self.hd]
    }

    fn v(&self, j: usize, h: usize) -> &'a [f64] {
        &self.data[j * 3 * self.d + 2 * self.d + h * self.hd..][..self.hd]
    }

    /// Offset of Q (`part` 0), K (1) or V (2) of token `i`, head `h`, in the packed layout.
    fn offset(&self, part: usize, i: usize, h: usize) -> usize {
        i * 3 * self.d + part * self.d + h * self.hd
    }

    fn mask_row<'m>(&self, mask: &'m [f64], h: usize, i: usize) -> &'m [f64] {
        &mask[(h * self.n + i) * self.n..][..self.n]
    }

    /// `softmax_j(Q_hi . K_hj / sqrt(hd))` into `row` (max-subtracted for stability).
    fn softmax_row(&self, h: usize, i: usize, row: &mut [f64]) {
        let scale = 1.0 / (self.hd as f64).sqrt();
        let qi = self.q(i, h);
        let mut max = f64::NEG_INFINITY;
        for j in 0..self.n {
            let s: f64 = qi.iter().zip(self.k(j, h)).map(|(a, b)| a * b).sum::<f64>() * scale;
            row[j] = s;
            max = max.max(s);
        }
        let mut sum = 0.0;
        for r in row.iter_mut() {
            *r = (*r - max).exp();
            sum += *r;
        }
        row.iter_mut().for_each(|r| *r /= sum);
    }
}

/// Self-attention backward: returns `dL/dx` and the weight gradients.
pub fn mha_bwd(
    w: &MhaWeights,
    x: &[f64],
    n: usize,
    attn_mask: Option<&[f64]>,
    cache: &MhaCache,
    dy: &[f64],
) -> (Vec<f64>, MhaWeights) {
    let d = w.d;
    let out = linear_bwd(&cache.heads_out, n, &w.out_proj_weight, d, d, dy);
    let view = Qkv::new(&cache.qkv, n, d, w.heads);
    let dqkv = attention_bwd(&view, w.heads, attn_mask, &out.dx);
    let inp = linear_bwd(x, n, &w.in_proj_weight, d, 3 * d, &dqkv);
    let grads = MhaWeights {
        d,
        heads: w.heads,
        in_proj_weight: inp.dw,
        in_proj_bias: inp.db,
        out_proj_weight: out.dw,
        out_proj_bias: out.db,
    };
    (inp.dx, grads)
}

/// `dL/dP` from `dL/dO`, recomputing each softmax row:
/// `dV_j += A'_ij dO_i`, `dA_ij = mask (dO_i . V_j)`, `dS = A (dA - sum(A dA))`,
/// `dQ_i += scale dS_ij K_j`, `dK_j += scale dS_ij Q_i`.
fn attention_bwd(view: &Qkv, heads: usize, mask: Option<&[f64]>, d_o: &[f64]) -> Vec<f64> {
    let (n, d, hd) = (view.n, view.d, view.hd);
    let scale = 1.0 / (hd as f64).sqrt();
    let mut dqkv = vec![0.0; n * 3 * d];
    let mut a = vec![0.0; n];
    let mut da = vec![0.0; n];
    for h in 0..heads {
        for i in 0..n {
            view.softmax_row(h, i, &mut a);
            let mrow = mask.map(|m| view.mask_row(m, h, i));
            let doi = &d_o[i * d + h * hd..][..hd];
            let mut dot_a_da = 0.0;
            for j in 0..n {
                let mj = mrow.map_or(1.0, |m| m[j]);
                da[j] = mj
                    * doi
                        .iter()
                        .zip(view.v(j, h))
                        .map(|(p, q)| p * q)
                        .sum::<f64>();
                dot_a_da += a[j] * da[j];
                let dvj = &mut dqkv[view.offset(2, j, h)..][..hd];
                for (acc, g) in dvj.iter_mut().zip(doi) {
                    *acc += a[j] * mj * g;
                }
            }
            let qo = view.offset(0, i, h);
            for j in 0..n {
                let ds = a[j] * (da[j] - dot_a_da) * scale;
                let ko = view.offset(1, j, h);
                for c in 0..hd {
                    dqkv[qo + c] += ds * view.data[ko + c];
                    dqkv[ko + c] += ds * view.data[qo + c];
                }
            }
        }
    }
    dqkv
}

/// Which post-norm block: with or without the residual around the feed-forward.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeedForward {
    /// The per-tap `TransformerEncoderBlock` (the feed-forward changes the width).
    NoResidual,
    /// The standard `nn.TransformerEncoderLayer` (`d_out == d_in`).
    Residual,
}

/// Weights of one post-norm block (names as in the PyTorch modules).
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderBlockWeights {
    /// `self_attn`.
    pub attn: MhaWeights,
    /// `norm1.weight`, `[d_in]`.
    pub norm1_weight: Vec<f64>,
    /// `norm1.bias`, `[d_in]`.
    pub norm1_bias: Vec<f64>,
    /// `linear1.weight`, `[d_hidden, d_in]`.
    pub linear1_weight: Vec<f64>,
    /// `linear1.bias`, `[d_hidden]`.
    pub linear1_bias: Vec<f64>,
    /// `linear2.weight`, `[d_out, d_hidden]`.
    pub linear2_weight: Vec<f64>,
    /// `linear2.bias`, `[d_out]`.
    pub linear2_bias: Vec<f64>,
    /// `norm2.weight`, `[d_out]`.
    pub norm2_weight: Vec<f64>,
    /// `norm2.bias`, `[d_out]`.
    pub norm2_bias: Vec<f64>,
    /// Input (attention) width.
    pub d_in: usize,
    /// Feed-forward hidden width.
    pub d_hidden: usize,
    /// Output width.
    pub d_out: usize,
}

impl EncoderBlockWeights {
    /// All-zero weights (also the shape of the gradients).
    pub fn zeros(d_in: usize, d_hidden: usize, d_out: usize, heads: usize) -> Self {
        EncoderBlockWeights {
            attn: MhaWeights::zeros(d_in, heads),
            norm1_weight: vec![0.0; d_in],
            norm1_bias: vec![0.0; d_in],
            linear1_weight: vec![0.0; d_hidden * d_in],
            linear1_bias: vec![0.0; d_hidden],
            linear2_weight: vec![0.0; d_out * d_hidden],
            linear2_bias: vec![0.0; d_out],
            norm2_weight: vec![0.0; d_out],
            norm2_bias: vec![0.0; d_out],
            d_in,
            d_hidden,
            d_out,
        }
    }

    /// Every tensor with its PyTorch name relative to the block (`self_attn.in_proj_weight`, ...).
    pub fn tensors_mut(&mut self) -> Vec<(String, &mut Vec<f64>)> {
        let mut v: Vec<(String, &mut Vec<f64>)> = self
            .attn
            .tensors_mut()
            .into_iter()
            .map(|(name, t)| (format!("self_attn.{name}"), t))
            .collect();
        let rest: [(&str, &mut Vec<f64>); 8] = [
            ("linear1.weight", &mut self.linear1_weight),
            ("linear1.bias", &mut self.linear1_bias),
            ("linear2.weight", &mut self.linear2_weight),
            ("linear2.bias", &mut self.linear2_bias),
            ("norm1.weight", &mut self.norm1_weight),
            ("norm1.bias", &mut self.norm1_bias),
            ("norm2.weight", &mut self.norm2_weight),
            ("norm2.bias", &mut self.norm2_bias),
        ];
        v.extend(rest.into_iter().map(|(name, t)| (name.to_string(), t)));
        v
    }
}

/// Dropout scale masks of one block (`None` everywhere in inference).
#[derive(Clone, Copy, Debug, Default)]
pub struct BlockMasks<'a> {
    /// On the attention weights, `[heads, n, n]`.
    pub attn: Option<&'a [f64]>,
    /// On the attention output before the residual, `[n, d_in]`.
    pub attn_out: Option<&'a [f64]>,
    /// After the ReLU, `[n, d_hidden]`.
    pub hidden: Option<&'a [f64]>,
    /// On `linear2`'s output, `[n, d_out]`.
    pub ff_out: Option<&'a [f64]>,
}

/// Intermediate values a block's backward needs.
#[derive(Clone, Debug, PartialEq)]
pub struct BlockCache {
    mha: MhaCache,
    r1: Vec<f64>,
    ln1: NormStats,
    x1: Vec<f64>,
    pre_relu: Vec<f64>,
    hidden: Vec<f64>,
    r2: Vec<f64>,
    ln2: NormStats,
}

/// Block forward (`x` is `[n, d_in]`, the result `[n, d_out]`).
///
/// # Panics
/// If `kind` is [`FeedForward::Residual`] and `d_out != d_in`, or a shape is wrong.
pub fn encoder_block_fwd(
    w: &EncoderBlockWeights,
    kind: FeedForward,
    x: &[f64],
    n: usize,
    masks: BlockMasks,
) -> (Vec<f64>, BlockCache) {
    let (di, dh, dout) = (w.d_in, w.d_hidden, w.d_out);
    assert!(
        kind == FeedForward::NoResidual || di == dout,
        "residual block needs d_out == d_in"
    );
    let (att, mha) = mha_fwd(&w.attn, x, n, masks.attn);
    let att = dropout_fwd(&att, masks.attn_out);
    let r1: Vec<f64> = x.iter().zip(&att).map(|(a, b)| a + b).collect();
    let (x1, ln1) = layer_norm_fwd(&r1, di, &w.norm1_weight, &w.norm1_bias);
    let pre_relu = linear_fwd(&x1, n, &w.linear1_weight, Some(&w.linear1_bias), di, dh);
    let hidden = dropout_fwd(&relu_fwd(&pre_relu), masks.hidden);
    let ff = linear_fwd(
        &hidden,
        n,
        &w.linear2_weight,
        Some(&w.linear2_bias),
        dh,
        dout,
    );
    let mut r2 = dropout_fwd(&ff, masks.ff_out);
    if kind == FeedForward::Residual {
        r2.iter_mut().zip(&x1).for_each(|(a, b)| *a += b);
    }
    let (y, ln2) = layer_norm_fwd(&r2, dout, &w.norm2_weight, &w.norm2_bias);
    let cache = BlockCache {
        mha,
        r1,
        ln1,
        x1,
        pre_relu,
        hidden,
        r2,
        ln2,
    };
    (y, cache)
}

/// Block backward: returns `dL/dx` and the gradients of every weight.
pub fn encoder_block_bwd(
    w: &EncoderBlockWeights,
    kind: FeedForward,
    x: &[f64],
    n: usize,
    masks: BlockMasks,
    cache: &BlockCache,
    dy: &[f64],
) -> (Vec<f64>, EncoderBlockWeights) {
    let (di, dh, dout) = (w.d_in, w.d_hidden, w.d_out);
    let ln2 = layer_norm_bwd(&cache.r2, dout, &cache.ln2, &w.norm2_weight, dy);
    let dff = dropout_bwd(&ln2.dx, masks.ff_out);
    let l2 = linear_bwd(&cache.hidden, n, &w.linear2_weight, dh, dout, &dff);
    let dpre = relu_bwd(&cache.pre_relu, &dropout_bwd(&l2.dx, masks.hidden));
    let l1 = linear_bwd(&cache.x1, n, &w.linear1_weight, di, dh, &dpre);
    let mut dx1 = l1.dx;
    if kind == FeedForward::Residual {
        dx1.iter_mut().zip(&ln2.dx).for_each(|(a, b)| *a += b);
    }
    let ln1 = layer_norm_bwd(&cache.r1, di, &cache.ln1, &w.norm1_weight, &dx1);
    let datt = dropout_bwd(&ln1.dx, masks.attn_out);
    let (dx_att, attn) = mha_bwd(&w.attn, x, n, masks.attn, &cache.mha, &datt);
    let dx: Vec<f64> = ln1.dx.iter().zip(&dx_att).map(|(a, b)| a + b).collect();
    let grads = EncoderBlockWeights {
        attn,
        norm1_weight: ln1.dweight,
        norm1_bias: ln1.dbias,
        linear1_weight: l1.dw,
        linear1_bias: l1.db,
        linear2_weight: l2.dw,
        linear2_bias: l2.db,
        norm2_weight: ln2.dweight,
        norm2_bias: ln2.dbias,
        d_in: di,
        d_hidden: dh,
        d_out: dout,
    };
    (dx, grads)
}

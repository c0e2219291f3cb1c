//! Multi-head self-attention on the GPU, forward and backward, in PyTorch's convention
//! (unbatched `X` `[N, d]`; `in_proj` rows Q, K, V; head `h` of `H` uses the channels
//! `[h d/H, (h+1) d/H)`; scores scaled by `1/sqrt(d/H)`); the reference is
//! [`crate::cpu::attention`].
//!
//! Memory: the forward walks over blocks of queries. For one block it forms every head's raw
//! scores `Q_blk,h K_h^T` (`[heads, rows, N]`), turns them into weights in place (row softmax,
//! dropout mask, per-row logsumexp kept for the backward) and multiplies by `V_h`; so at most one
//! `heads x rows x N` block exists, never `N x N x heads`, and the block height is chosen from a
//! scratch budget (or forced with [`MhaOptions::block_rows`]). The backward recomputes each block's
//! weights from the stored logsumexp, FlashAttention-style: `dA' = dO V^T`,
//! `dS = scale P (m dA' - D)` with `D_i = rowsum(dO_i O_i)`, `dQ_blk = dS K`, and `dK += dS^T Q`,
//! `dV += (P m)^T dO` summed over the blocks in a fixed order (deterministic, no atomics).
//!
//! On CPU adapters with 8-lane subgroups and heads at most 8 wide (the kernels take up to 16,
//! but lose there: [`FUSED_PICK_HEAD_WIDTH`]), [`AttnKernel::Fused`] replaces that per-block chain (3 dispatches forward and 6 backward per query block, see
//! below) by one fused dispatch forward and two backward (`shaders/attention_fused.wgsl`, online
//! softmax, rows shared by subgroup shuffles); the same logsumexp and mask conventions hold, so
//! both kernels meet the same reference. On lavapipe it is about 2x faster at the tiny preset's
//! narrow tap blocks (405 tokens x 16, projections included: 4.3 ms forward against 9.6 ms
//! blocked, BENCHMARKS.md), where the score products are too thin to pay for their dispatches.
//!
//! Every matrix product, the projections and the per-block score and value products alike, goes
//! through [`crate::ops::matmul`], which brings its adapter-specific kernels (the subgroup
//! broadcast tile on lavapipe, portable register and workgroup tiles elsewhere). The per-head
//! products of a block are one batched dispatch over strided views
//! ([`matmul::matmul_batched`]): `Q_h`, `K_h`, `V_h` are read in place from the packed
//! projection and `O_h`, `dQ_h`, `dK_h`, `dV_h` written in place into theirs, so a query block
//! costs 3 dispatches forward and 6 backward whatever the number of heads. The kernels of
//! `shaders/attention.wgsl` only take row softmaxes and do the element-wise backward steps.
//!
//! Dropout on the attention weights is a counter-based hash of `(seed, head, i, j)`
//! ([`AttnDropout`]), so the backward regenerates the mask and [`AttnDropout::mask`] gives the CPU
//! reference the identical mask.
//!
//! Segments ([`mha_forward_segments`]): several clouds stacked along the rows, each attending
//! only to its own rows, in one call. The fused kernels take a table of 64-row workgroups,
//! each inside one segment, so all segments go in one dispatch; the blocked path walks the
//! query blocks of each segment on views of the stacked tensors. Either way a segment's rows
//! are computed exactly as for that cloud alone (`i`, `j` of the dropout hash counted within
//! the segment, the seed varied per segment by [`AttnDropout::for_segment`]). The projections
//! run once over all the rows.

use bytemuck::{Pod, Zeroable};

use crate::cpu::attention as reference;
use crate::gpu::{Access, Bind, DType, Gpu, Kernel, Recorder, Shader, Tensor, W2R};
use crate::ops::matmul::{self, MatmulSpec, Trans, Variant, View};
use crate::ops::{to_f32, to_f64};
use crate::{Error, Result};

pub use crate::cpu::attention::HEADS;

/// Scratch bytes of one score block on CPU adapters and on GPUs (capped by the binding limit).
const CPU_SCRATCH: usize = 32 << 20;
const GPU_SCRATCH: usize = 128 << 20;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct Params {
    u: [u32; 6],
    threshold: u32,
    seed: u32,
    scale: f32,
    keep_scale: f32,
    lse_stride: u32,
    lse_off: u32,
}

const SOFTMAX: Kernel = Kernel {
    shader: Shader::Attention,
    entry: "softmax_rows",
    bindings: &[Access::Uniform, Access::ReadWrite, Access::ReadWrite],
    workgroup: 64,
};
const FOUR: &[Access] = W2R[2];
const DELTA: Kernel = Kernel {
    shader: Shader::Attention,
    entry: "delta_rows",
    bindings: FOUR,
    workgroup: 64,
};
const SOFTMAX_BWD: Kernel = Kernel {
    shader: Shader::Attention,
    entry: "softmax_bwd",
    bindings: FOUR,
    workgroup: 64,
};

/// Forward: O, lse, qkv and the workgroup table; backward adds dO and D.
const FUSED_BINDINGS: &[Access] = W2R[2];
const FUSED_BWD_BINDINGS: &[Access] = W2R[4];
const FUSED: Kernel = Kernel {
    shader: Shader::AttentionFused,
    entry: "attend_fused",
    bindings: FUSED_BINDINGS,
    workgroup: 64,
};
const FUSED_DQ: Kernel = Kernel {
    shader: Shader::AttentionFused,
    entry: "attend_fused_dq",
    bindings: FUSED_BWD_BINDINGS,
    workgroup: 64,
};
const FUSED_DKV: Kernel = Kernel {
    shader: Shader::AttentionFused,
    entry: "attend_fused_dkv",
    bindings: FUSED_BWD_BINDINGS,
    workgroup: 64,
};
/// Widest head the fused kernels take (their register arrays, `MAX_HD` in the shader).
const FUSED_MAX_HEAD_WIDTH: usize = 16;
/// Widest head [`AttnKernel::pick`] gives the fused kernels. On lavapipe (`cargo bench --bench
/// head -- "gpu (Fused|Blocked)"`, 2026-12-20) they win at heads of 4 (405 x 16: 5.9 / 6.6 ms
/// forward / backward against 7.4 / 10.8 blocked), tie at 8 (484 x 32: 6.8 / 15.8 against
/// 8.5 / 16.3) and lose at 16, where their backward is 3.5-9x slower (150 x 64: 16.6 ms against
/// 4.8; 484 x 64: 145 ms against 16.6).
const FUSED_PICK_HEAD_WIDTH: usize = 8;

/// How the score, softmax and value steps run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttnKernel {
    /// Query blocks through batched [`crate::ops::matmul`] products (all heads in one dispatch)
    /// and row-softmax kernels: any width, any adapter; the fast path on GPUs and for wide
    /// heads.
    Blocked,
    /// One dispatch for the forward and two for the backward, all heads at once, rows shared by
    /// subgroup shuffles (`shaders/attention_fused.wgsl`): CPU adapters with 8-lane subgroups and
    /// heads at most 16 wide; [`AttnKernel::pick`] takes it for heads up to 8 wide, where the
    /// blocked path's thin score products cost more than they compute (from 16 on the blocked
    /// path wins on lavapipe: [`FUSED_PICK_HEAD_WIDTH`]).
    Fused,
}

impl AttnKernel {
    /// Both kernels.
    pub const ALL: [AttnKernel; 2] = [AttnKernel::Blocked, AttnKernel::Fused];

    /// Whether this kernel runs on `gpu` for heads `head_width` wide.
    pub fn available(self, gpu: &Gpu, head_width: usize) -> bool {
        match self {
            AttnKernel::Blocked => true,
            AttnKernel::Fused => {
                gpu.caps().subgroups
                    && gpu.caps().subgroup_size == (8, 8)
                    && (1..=FUSED_MAX_HEAD_WIDTH).contains(&head_width)
            }
        }
    }

    /// The adapter's best kernel for heads `head_width` wide.
    pub fn pick(gpu: &Gpu, head_width: usize) -> AttnKernel {
        if gpu.is_cpu()
            && head_width <= FUSED_PICK_HEAD_WIDTH
            && AttnKernel::Fused.available(gpu, head_width)
        {
            AttnKernel::Fused
        } else {
            AttnKernel::Blocked
        }
    }
}

/// Uniform block of `shaders/attention_fused.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FusedParams {
    n: u32,
    d: u32,
    threshold: u32,
    seed: u32,
    scale: f32,
    keep_scale: f32,
    _pad: [u32; 2],
}

/// Dropout on the attention weights: weight `(h, i, j)` is kept when
/// `lowbias32(j ^ lowbias32(i ^ lowbias32(h ^ lowbias32(seed)))) >> 8 >= round(p 2^24)` and
/// then scaled by `1 / (1 - p)`. The GPU evaluates the same integer hash.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttnDropout {
    /// Drop probability, in `[0, 1)`.
    pub p: f32,
    /// Seed; draw a fresh one per step (the backward must reuse the forward's).
    pub seed: u32,
}

/// Wellons' "lowbias32" mixer, as in `shaders/attention.wgsl`.
fn mix32(v: u32) -> u32 {
    let mut x = v;
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}

impl AttnDropout {
    fn check(&self) -> Result<()> {
        if !(0.0..1.0).contains(&self.p) {
            return Err(Error::Invalid(format!(
                "attention dropout p = {} is outside [0, 1)",
                self.p
            )));
        }
        Ok(())
    }

    /// The integer keep threshold on 24-bit hash values (0: nothing is dropped).
    fn threshold(&self) -> u32 {
        (f64::from(self.p) * f64::from(1u32 << 24)).round() as u32
    }

    /// Scale of a kept weight.
    pub fn keep_scale(&self) -> f32 {
        if self.threshold() == 0 {
            1.0
        } else {
            1.0 / (1.0 - self.p)
        }
    }

    /// The mask value of weight `(head, i, j)`: 0 or [`AttnDropout::keep_scale`].
    pub fn scale(&self, head: u32, i: u32, j: u32) -> f32 {
        let t = self.threshold();
        if t == 0 {
            return 1.0;
        }
        let u = mix32(j ^ mix32(i ^ mix32(head ^ mix32(self.seed)))) >> 8;
        if u >= t {
            self.keep_scale()
        } else {
            0.0
        }
    }

    /// The dropout of segment `index` of a batch ([`mha_forward_segments`]): the seed xor
    /// `index * 0x9e3779b9`, so segment 0 drops what a lone cloud drops.
    pub fn for_segment(&self, index: usize) -> AttnDropout {
        AttnDropout {
            p: self.p,
            seed: self.seed ^ (index as u32).wrapping_mul(0x9e37_79b9),
        }
    }

    /// The whole `[heads, n, n]` scale mask, as [`crate::cpu::attention::mha_fwd`] takes it.
    pub fn mask(&self, heads: usize, n: usize) -> Vec<f64> {
        let mut m = Vec::with_capacity(heads * n * n);
        for h in 0..heads as u32 {
            for i in 0..n as u32 {
                m.extend((0..n as u32).map(|j| f64::from(self.scale(h, i, j))));
            }
        }
        m
    }
}

/// Weights of one `nn.MultiheadAttention` on the device (PyTorch layouts, f32).
#[derive(Clone, Debug)]
pub struct MhaWeights {
    /// Model width `d`.
    pub d: usize,
    /// Number of heads (divides `d`).
    pub heads: usize,
    /// `[3d, d]`, rows Q, K, V.
    pub in_proj_weight: Tensor,
    /// `[3d]`.
    pub in_proj_bias: Tensor,
    /// `[d, d]`.
    pub out_proj_weight: Tensor,
    /// `[d]`.
    pub out_proj_bias: Tensor,
}

impl MhaWeights {
    /// Upload reference weights (rounded to f32).
    pub fn upload(gpu: &Gpu, w: &reference::MhaWeights) -> Result<Self> {
        let d = w.d;
        Ok(MhaWeights {
            d,
            heads: w.heads,
            in_proj_weight: gpu.upload(&to_f32(&w.in_proj_weight), &[3 * d, d])?,
            in_proj_bias: gpu.upload(&to_f32(&w.in_proj_bias), &[3 * d])?,
            out_proj_weight: gpu.upload(&to_f32(&w.out_proj_weight), &[d, d])?,
            out_proj_bias: gpu.upload(&to_f32(&w.out_proj_bias), &[d])?,
        })
    }

    /// Zero-filled weights of width `d` (also the shape of the gradients).
    pub fn zeros(gpu: &Gpu, d: usize, heads: usize) -> Result<Self> {
        check_heads(d, heads)?;
        Ok(MhaWeights {
            d,
            heads,
            in_proj_weight: gpu.zeros(&[3 * d, d], DType::F32)?,
            in_proj_bias: gpu.zeros(&[3 * d], DType::F32)?,
            out_proj_weight: gpu.zeros(&[d, d], DType::F32)?,
            out_proj_bias: gpu.zeros(&[d], DType::F32)?,
        })
    }

    /// Read back into the reference layout (f64).
    pub fn download(&self, gpu: &Gpu) -> Result<reference::MhaWeights> {
        Ok(reference::MhaWeights {
            d: self.d,
            heads: self.heads,
            in_proj_weight: to_f64(&gpu.read::<f32>(&self.in_proj_weight)?),
            in_proj_bias: to_f64(&gpu.read::<f32>(&self.in_proj_bias)?),
            out_proj_weight: to_f64(&gpu.read::<f32>(&self.out_proj_weight)?),
            out_proj_bias: to_f64(&gpu.read::<f32>(&self.out_proj_bias)?),
        })
    }

    fn check(&self) -> Result<()> {
        check_heads(self.d, self.heads)?;
        let d = self.d;
        let want: [(&Tensor, &[usize], &str); 4] = [
            (&self.in_proj_weight, &[3 * d, d], "in_proj_weight"),
            (&self.in_proj_bias, &[3 * d], "in_proj_bias"),
            (&self.out_proj_weight, &[d, d], "out_proj.weight"),
            (&self.out_proj_bias, &[d], "out_proj.bias"),
        ];
        for (t, shape, name) in want {
            if t.shape() != shape || t.dtype() != DType::F32 {
                return Err(Error::Invalid(format!(
                    "mha: {name} is {:?} {:?}, expected {shape:?} f32",
                    t.shape(),
                    t.dtype()
                )));
            }
        }
        Ok(())
    }
}

fn check_heads(d: usize, heads: usize) -> Result<()> {
    if heads == 0 || !d.is_multiple_of(heads) {
        return Err(Error::Invalid(format!(
            "mha: {heads} heads do not divide width {d}"
        )));
    }
    Ok(())
}

/// Training and kernel options of one attention call.
#[derive(Clone, Copy, Debug, Default)]
pub struct MhaOptions {
    /// Dropout on the attention weights (training only); the backward needs the same value.
    pub dropout: Option<AttnDropout>,
    /// Queries per block; `None` picks the largest block within the scratch budget.
    pub block_rows: Option<usize>,
    /// Force a matrix-product kernel (tests, benchmarks); `None` picks the adapter's best.
    pub variant: Option<Variant>,
    /// Force the score/softmax/value kernel (tests, benchmarks); `None` picks the adapter's
    /// best for the head width ([`AttnKernel::pick`]). `block_rows` applies to the blocked one.
    pub kernel: Option<AttnKernel>,
}

/// What [`mha_backward`] needs from [`mha_forward`].
#[derive(Clone, Debug)]
pub struct MhaCache {
    /// The packed projection `P = [Q | K | V]`, `[N, 3d]`.
    pub qkv: Tensor,
    /// The concatenated head outputs `O`, `[N, d]`.
    pub heads_out: Tensor,
    /// Logsumexp of each scaled score row, `[heads, N]`.
    pub lse: Tensor,
}

/// Where [`mha_backward`] writes.
#[derive(Clone, Copy, Debug)]
pub struct MhaGradients<'a> {
    /// `dL/dX`, `[N, d]`; `None` when the input needs no gradient.
    pub dx: Option<&'a Tensor>,
    /// Weight gradients, same shapes as the weights.
    pub weights: &'a MhaWeights,
    /// Add to the existing values (of `dx` too) instead of overwriting them.
    pub accumulate: bool,
}

/// Floating-point operations of one forward: projections `8 N d^2`, scores and values `4 N^2 d`.
pub fn forward_flops(n: usize, d: usize) -> f64 {
    let (n, d) = (n as f64, d as f64);
    8.0 * n * d * d + 4.0 * n * n * d
}

/// Floating-point operations of one backward as executed: projections `16 N d^2`, and five
/// `N^2 d` products per head block (recomputed scores, `dA'`, `dQ`, `dK`, `dV`), `10 N^2 d`.
pub fn backward_flops(n: usize, d: usize) -> f64 {
    let (n, d) = (n as f64, d as f64);
    16.0 * n * d * d + 10.0 * n * n * d
}

/// Shapes and per-call constants shared by the forward and the backward. A plan covers the
/// `total` rows of `x`; [`Plan::segment`] narrows it to one segment's `n` rows from `start`.
#[derive(Clone)]
struct Plan {
    n: usize,
    start: usize,
    total: usize,
    segments: Vec<usize>,
    d: usize,
    heads: usize,
    hd: usize,
    block: usize,
    variant: Option<Variant>,
    dropout: Option<AttnDropout>,
    kernel: AttnKernel,
}

impl Plan {
    fn new(
        gpu: &Gpu,
        w: &MhaWeights,
        x: &Tensor,
        segments: &[usize],
        opts: &MhaOptions,
    ) -> Result<Plan> {
        w.check()?;
        let d = w.d;
        let total = match x.shape() {
            &[n, c] if c == d && x.dtype() == DType::F32 => n,
            s => {
                return Err(Error::Invalid(format!(
                    "mha: x is {s:?} {:?}, expected [N, {d}] f32",
                    x.dtype()
                )))
            }
        };
        if segments.iter().sum::<usize>() != total || segments.contains(&0) {
            return Err(Error::Invalid(format!(
                "mha: segments {segments:?} do not split {total} rows into non-empty parts"
            )));
        }
        if let Some(drop) = &opts.dropout {
            drop.check()?;
        }
        let budget = if gpu.is_cpu() {
            CPU_SCRATCH
        } else {
            GPU_SCRATCH
        }
        .min(gpu.caps().max_storage_binding as usize);
        // One block holds the scores of every head: `heads x rows` rows of the longest
        // segment's keys, padded to whole vec4s ([`Plan::score_stride`]).
        let longest = segments.iter().copied().max().unwrap_or(0);
        let row_bytes = 4 * longest.max(1).next_multiple_of(4) * w.heads;
        let block = opts
            .block_rows
            .unwrap_or(budget / row_bytes)
            .clamp(1, longest.max(1));
        let hd = d / w.heads;
        let kernel = match opts.kernel {
            Some(k) if !k.available(gpu, hd) => {
                return Err(Error::Invalid(format!(
                    "mha: the {k:?} attention kernel cannot run heads {hd} wide on {}",
                    gpu.adapter().name
                )))
            }
            Some(k) => k,
            // One fused dispatch covers at most max_workgroups_per_dim workgroups of 64 rows;
            // past that (millions of tokens) the blocked kernel streams query blocks instead.
            None if fused_entries(segments, FUSED.workgroup as usize)
                > gpu.caps().max_workgroups_per_dim as usize =>
            {
                AttnKernel::Blocked
            }
            None => AttnKernel::pick(gpu, hd),
        };
        Ok(Plan {
            n: longest,
            start: 0,
            total,
            segments: segments.to_vec(),
            d,
            heads: w.heads,
            hd,
            block,
            variant: opts.variant,
            dropout: opts.dropout,
            kernel,
        })
    }

    /// The plan of segment `index` (rows `[start, start + n)`), its dropout seeded for it.
    fn segment(&self, index: usize, start: usize) -> Plan {
        Plan {
            n: self.segments[index],
            start,
            segments: Vec::new(),
            dropout: self.dropout.map(|d| d.for_segment(index)),
            ..self.clone()
        }
    }

    /// Every segment's plan, in order.
    fn segment_plans(&self) -> Vec<Plan> {
        let mut start = 0;
        (0..self.segments.len())
            .map(|i| {
                let p = self.segment(i, start);
                start += self.segments[i];
                p
            })
            .collect()
    }

    /// `(first row, rows)` of every query block, rows counted within the segment.
    fn blocks(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.n)
            .step_by(self.block)
            .map(|s| (s, self.block.min(self.n - s)))
    }

    fn params(&self, u: [u32; 6]) -> Params {
        let drop = self.dropout.unwrap_or(AttnDropout { p: 0.0, seed: 0 });
        Params {
            u,
            threshold: drop.threshold(),
            seed: drop.seed,
            scale: 1.0 / (self.hd as f32).sqrt(),
            keep_scale: drop.keep_scale(),
            lse_stride: self.total as u32,
            lse_off: self.start as u32,
        }
    }

    fn fused_params(&self) -> FusedParams {
        let drop = self.dropout.unwrap_or(AttnDropout { p: 0.0, seed: 0 });
        FusedParams {
            n: self.total as u32,
            d: self.d as u32,
            threshold: drop.threshold(),
            seed: drop.seed,
            scale: 1.0 / (self.hd as f32).sqrt(),
            keep_scale: drop.keep_scale(),
            _pad: [0; 2],
        }
    }

    /// The fused kernels' workgroup table: per block of 64 rows of a segment, the segment's
    /// first row, its length, the block's first row within it and the segment's index.
    fn fused_table(&self, r: &Recorder<'_>, per_group: usize) -> Result<Tensor> {
        let mut table = Vec::with_capacity(4 * fused_entries(&self.segments, per_group));
        let mut start = 0u32;
        for (index, &n) in self.segments.iter().enumerate() {
            for row0 in (0..n).step_by(per_group) {
                table.extend([start, n as u32, row0 as u32, index as u32]);
            }
            start += n as u32;
        }
        r.gpu().upload(&table, &[table.len()])
    }

    /// Record a fused kernel over every (row, head): workgroup x covers 64 rows of one
    /// segment, y the head. `binds` are the kernel's, the table going in as the fourth.
    fn fused(&self, r: &mut Recorder<'_>, kernel: &Kernel, binds: &[Bind<'_>]) -> Result<()> {
        if self.total == 0 {
            return Ok(());
        }
        let per_group = kernel.workgroup as usize;
        let groups = u32_of(fused_entries(&self.segments, per_group), "token blocks")?;
        if groups > r.gpu().caps().max_workgroups_per_dim {
            return Err(Error::Invalid(format!(
                "mha: {} tokens exceed one fused dispatch; use the blocked kernel",
                self.total
            )));
        }
        let table = self.fused_table(r, per_group)?;
        let mut all = binds[..3].to_vec();
        all.push(table.bind());
        all.extend_from_slice(&binds[3..]);
        let constants = [("HD", self.hd as u32)];
        r.dispatch_groups(
            kernel,
            &constants,
            &self.fused_params(),
            &all,
            [groups, self.heads as u32, 1],
        )
    }

    fn spec<'a>(
        &self,
        ta: Trans,
        tb: Trans,
        bias: Option<&'a Tensor>,
        beta: f32,
    ) -> MatmulSpec<'a> {
        MatmulSpec {
            ta,
            tb,
            bias,
            beta,
            variant: self.variant,
        }
    }

    /// Head `h`'s part `part` (0 Q, 1 K, 2 V) of the packed projection for `rows` tokens from
    /// the segment's row `row0`, as a batch over the heads (`width` 3d), or of a `[N, d]`
    /// matrix (`width` d, part 0): `rows x hd` with row stride `width`, the next head `hd`
    /// columns on.
    fn heads_view<'t>(
        &self,
        t: &'t Tensor,
        width: usize,
        part: usize,
        (row0, rows): (usize, usize),
    ) -> View<'t> {
        let offset = (self.start + row0) * width + part * self.d;
        View::strided(t, rows, self.hd, width, offset).batched(self.hd)
    }

    /// Row stride of the score blocks: the segment's `n` rounded up to whole vec4s, so that
    /// every product that reads or writes them takes the matmul's vec4 kernel whatever `n` is
    /// (the padding columns are never read by the softmax kernels and zeroed where a product
    /// reads them).
    fn score_stride(&self) -> usize {
        self.n.next_multiple_of(4)
    }

    /// The `[heads, rows, n]` score block in a scratch tensor, one head after the other.
    fn scores_view<'t>(&self, t: &'t Tensor, rows: usize) -> View<'t> {
        let stride = self.score_stride();
        View::strided(t, rows, self.n, stride, 0).batched(rows * stride)
    }

    /// `C_h = op(A_h) op(B_h) (+ beta C_h)` for every head in one dispatch.
    fn heads_product(
        &self,
        r: &mut Recorder<'_>,
        (a, b, c): (View<'_>, View<'_>, View<'_>),
        (ta, tb): (Trans, Trans),
        beta: f32,
    ) -> Result<()> {
        let spec = self.spec(ta, tb, None, beta);
        matmul::matmul_batched(r, a, b, c, self.heads, spec)
    }

    /// The row-softmax kernel's parameters for the block `(row0, rows)` of every head.
    fn block_params(&self, (row0, rows): (usize, usize)) -> Params {
        self.params([
            rows as u32,
            self.n as u32,
            row0 as u32,
            self.heads as u32,
            self.score_stride() as u32,
            0,
        ])
    }

    /// Invocations of the row kernels: one per (head, row of the block).
    fn block_rows(&self, rows: usize) -> Result<u32> {
        u32_of(rows * self.heads, "block rows x heads")
    }
}

/// Workgroups of `per_group` rows the fused kernels run over `segments`.
fn fused_entries(segments: &[usize], per_group: usize) -> usize {
    segments.iter().map(|n| n.div_ceil(per_group)).sum()
}

fn u32_of(x: usize, what: &str) -> Result<u32> {
    u32::try_from(x).map_err(|_| Error::Invalid(format!("mha: {what} = {x} exceeds 32 bits")))
}

/// Per-block device scratch: the score block of every head, `[heads * block, N]` (rows padded
/// to [`Plan::score_stride`]), and in the backward its gradient; a shorter last block uses the
/// front of the same tensors.
struct Scratch {
    /// Scores, then weights.
    scores: Tensor,
    /// `dA'`, then `dS` (backward only).
    dscores: Option<Tensor>,
}

impl Scratch {
    fn new(gpu: &Gpu, plan: &Plan, backward: bool) -> Result<Scratch> {
        let block = || gpu.empty(&[plan.heads * plan.block, plan.score_stride()], DType::F32);
        Ok(Scratch {
            scores: block()?,
            dscores: backward.then(block).transpose()?,
        })
    }
}

/// One segment of all `x`'s rows (none for an empty `x`).
fn lone(x: &Tensor) -> Vec<usize> {
    match x.shape().first() {
        Some(&n) if n > 0 => vec![n],
        _ => Vec::new(),
    }
}

/// Record the self-attention forward `y = MHA(x)` (`x`, `y` `[N, d]`) and return what the
/// backward needs. With `opts.dropout` the attention weights are dropped as [`AttnDropout`] says.
pub fn mha_forward(
    r: &mut Recorder<'_>,
    w: &MhaWeights,
    x: &Tensor,
    y: &Tensor,
    opts: &MhaOptions,
) -> Result<MhaCache> {
    mha_forward_segments(r, w, x, &lone(x), y, opts)
}

/// [`mha_forward`] of several clouds stacked in `x`: `segments` are their row counts (each
/// above 0, summing to `N`), and a row attends only to the rows of its own segment. Each
/// segment's rows come out bit for bit as they do for that cloud alone, except that segment
/// `s` drops attention weights with [`AttnDropout::for_segment`]`(s)`.
pub fn mha_forward_segments(
    r: &mut Recorder<'_>,
    w: &MhaWeights,
    x: &Tensor,
    segments: &[usize],
    y: &Tensor,
    opts: &MhaOptions,
) -> Result<MhaCache> {
    let gpu = r.gpu();
    let plan = Plan::new(gpu, w, x, segments, opts)?;
    let (n, d) = (plan.total, plan.d);
    let qkv = gpu.empty(&[n, 3 * d], DType::F32)?;
    let spec = plan.spec(Trans::No, Trans::Yes, Some(&w.in_proj_bias), 0.0);
    matmul::matmul(r, x, &w.in_proj_weight, &qkv, spec)?;
    let cache = MhaCache {
        qkv,
        heads_out: gpu.empty(&[n, d], DType::F32)?,
        lse: gpu.empty(&[plan.heads, n], DType::F32)?,
    };
    match plan.kernel {
        AttnKernel::Blocked => attend(r, &plan, &cache)?,
        AttnKernel::Fused => plan.fused(
            r,
            &FUSED,
            &[cache.heads_out.bind(), cache.lse.bind(), cache.qkv.bind()],
        )?,
    }
    let spec = plan.spec(Trans::No, Trans::Yes, Some(&w.out_proj_bias), 0.0);
    matmul::matmul(r, &cache.heads_out, &w.out_proj_weight, y, spec)?;
    Ok(cache)
}

/// `O = [softmax(Q_h K_h^T scale) m V_h]_h` block by block, with the logsumexp of every row:
/// per block one batched product for the scores, one softmax over every head's rows and one
/// batched product writing each head's columns of `O`.
fn attend(r: &mut Recorder<'_>, whole: &Plan, cache: &MhaCache) -> Result<()> {
    let s = Scratch::new(r.gpu(), whole, false)?;
    for plan in whole.segment_plans() {
        attend_segment(r, &plan, &s, cache)?;
    }
    Ok(())
}

fn attend_segment(r: &mut Recorder<'_>, plan: &Plan, s: &Scratch, cache: &MhaCache) -> Result<()> {
    let (n, d) = (plan.n, plan.d);
    for blk @ (_, rows) in plan.blocks() {
        let q = plan.heads_view(&cache.qkv, 3 * d, 0, blk);
        let k = plan.heads_view(&cache.qkv, 3 * d, 1, (0, n));
        let v = plan.heads_view(&cache.qkv, 3 * d, 2, (0, n));
        let scores = plan.scores_view(&s.scores, rows);
        let o = plan.heads_view(&cache.heads_out, d, 0, blk);
        plan.heads_product(r, (q, k, scores), (Trans::No, Trans::Yes), 0.0)?;
        r.dispatch(
            &SOFTMAX,
            &[],
            &plan.block_params(blk),
            &[s.scores.bind(), cache.lse.bind()],
            plan.block_rows(rows)?,
        )?;
        plan.heads_product(r, (scores, v, o), (Trans::No, Trans::No), 0.0)?;
    }
    Ok(())
}

/// Record the self-attention backward from `dy` (`[N, d]`): `dL/dX` and every weight gradient.
/// `x`, `opts` (its dropout seed above all) and `cache` must be the forward's.
pub fn mha_backward(
    r: &mut Recorder<'_>,
    w: &MhaWeights,
    x: &Tensor,
    cache: &MhaCache,
    dy: &Tensor,
    grads: &MhaGradients<'_>,
    opts: &MhaOptions,
) -> Result<()> {
    mha_backward_segments(r, w, x, &lone(x), cache, dy, grads, opts)
}

/// The backward of [`mha_forward_segments`]: `segments`, `x`, `opts` and `cache` must be the
/// forward's; the weight gradients sum over every segment.
#[allow(clippy::too_many_arguments)]
pub fn mha_backward_segments(
    r: &mut Recorder<'_>,
    w: &MhaWeights,
    x: &Tensor,
    segments: &[usize],
    cache: &MhaCache,
    dy: &Tensor,
    grads: &MhaGradients<'_>,
    opts: &MhaOptions,
) -> Result<()> {
    let gpu = r.gpu();
    let plan = Plan::new(gpu, w, x, segments, opts)?;
    grads.weights.check()?;
    if grads.weights.d != plan.d {
        return Err(Error::Invalid(format!(
            "mha: gradients of width {} for weights of width {}",
            grads.weights.d, plan.d
        )));
    }
    let (n, d) = (plan.total, plan.d);
    let g = grads.weights;
    let beta = if grads.accumulate { 1.0 } else { 0.0 };
    // Out projection: dO = dy W_o, dW_o (+)= dy^T O, db_o (+)= column sums of dy.
    let d_heads = gpu.empty(&[n, d], DType::F32)?;
    let nn = plan.spec(Trans::No, Trans::No, None, 0.0);
    matmul::matmul(r, dy, &w.out_proj_weight, &d_heads, nn)?;
    let tn = plan.spec(Trans::Yes, Trans::No, None, beta);
    matmul::matmul(r, dy, &cache.heads_out, &g.out_proj_weight, tn)?;
    matmul::column_sums(r, dy, &g.out_proj_bias, beta)?;

    let dqkv = gpu.empty(&[n, 3 * d], DType::F32)?;
    attend_backward(r, &plan, cache, &d_heads, &dqkv)?;

    // In projection: dX (+)= dP W_in, dW_in (+)= dP^T X, db_in (+)= column sums of dP.
    if let Some(dx) = grads.dx {
        let spec = plan.spec(Trans::No, Trans::No, None, beta);
        matmul::matmul(r, &dqkv, &w.in_proj_weight, dx, spec)?;
    }
    let tn = plan.spec(Trans::Yes, Trans::No, None, beta);
    matmul::matmul(r, &dqkv, x, &g.in_proj_weight, tn)?;
    matmul::column_sums(r, &dqkv, &g.in_proj_bias, beta)
}

/// `dP = [dQ | dK | dV]` (`[N, 3d]`) from `dO` (`[N, d]`), recomputing every block's weights.
fn attend_backward(
    r: &mut Recorder<'_>,
    plan: &Plan,
    cache: &MhaCache,
    d_heads: &Tensor,
    dqkv: &Tensor,
) -> Result<()> {
    let gpu = r.gpu();
    let (n, d, hd) = (plan.total, plan.d, plan.hd);
    // D_i = rowsum(dO_i * O_i) per head.
    let delta = gpu.empty(&[plan.heads, n], DType::F32)?;
    let params = plan.params([n as u32, d as u32, hd as u32, plan.heads as u32, 0, 0]);
    r.dispatch(
        &DELTA,
        &[],
        &params,
        &[
            delta.bind(),
            delta.bind(),
            d_heads.bind(),
            cache.heads_out.bind(),
        ],
        u32_of(n * plan.heads, "tokens x heads")?,
    )?;
    if plan.kernel == AttnKernel::Fused {
        // dQ, then dK and dV, each into its own columns of dP.
        let binds = [
            dqkv.bind(),
            cache.lse.bind(),
            cache.qkv.bind(),
            d_heads.bind(),
            delta.bind(),
        ];
        plan.fused(r, &FUSED_DQ, &binds)?;
        return plan.fused(r, &FUSED_DKV, &binds);
    }
    let s = Scratch::new(gpu, plan, true)?;
    for seg in plan.segment_plans() {
        for blk in seg.blocks() {
            let block = Block {
                blk,
                inputs: [&cache.qkv, d_heads, &cache.lse, &delta],
                dqkv,
            };
            block_backward(r, &seg, &s, &block)?;
        }
    }
    Ok(())
}

/// One query block of the backward, every head at once.
struct Block<'a> {
    /// `(first row, rows)`.
    blk: (usize, usize),
    /// The packed projection, dO, the logsumexp and D.
    inputs: [&'a Tensor; 4],
    /// `dP = [dQ | dK | dV]`, `[N, 3d]`.
    dqkv: &'a Tensor,
}

/// Recompute the block's scores, `dA' = dO V^T`, the element-wise step to `dS` and the weights,
/// then `dQ_blk = dS K`, `dK (+)= dS^T Q_blk`, `dV (+)= (P m)^T dO_blk`, each one batched
/// dispatch over the heads. The first block overwrites dK and dV, later ones add to them in
/// block order, so the sums are deterministic.
fn block_backward(r: &mut Recorder<'_>, plan: &Plan, s: &Scratch, b: &Block<'_>) -> Result<()> {
    let (n, d) = (plan.n, plan.d);
    let [qkv, d_heads, lse, delta] = b.inputs;
    let ds = s.dscores.as_ref().expect("backward scratch");
    let blk @ (row0, rows) = b.blk;
    let q = plan.heads_view(qkv, 3 * d, 0, blk);
    let k = plan.heads_view(qkv, 3 * d, 1, (0, n));
    let v = plan.heads_view(qkv, 3 * d, 2, (0, n));
    let d_o = plan.heads_view(d_heads, d, 0, blk);
    let scores = plan.scores_view(&s.scores, rows);
    let dscores = plan.scores_view(ds, rows);
    let (nn, nt, tn) = (
        (Trans::No, Trans::No),
        (Trans::No, Trans::Yes),
        (Trans::Yes, Trans::No),
    );
    plan.heads_product(r, (q, k, scores), nt, 0.0)?;
    plan.heads_product(r, (d_o, v, dscores), nt, 0.0)?;
    r.dispatch(
        &SOFTMAX_BWD,
        &[],
        &plan.block_params(blk),
        &[s.scores.bind(), ds.bind(), lse.bind(), delta.bind()],
        plan.block_rows(rows)?,
    )?;
    let dq = plan.heads_view(b.dqkv, 3 * d, 0, blk);
    plan.heads_product(r, (dscores, k, dq), nn, 0.0)?;
    let beta = if row0 == 0 { 0.0 } else { 1.0 };
    let dk = plan.heads_view(b.dqkv, 3 * d, 1, (0, n));
    plan.heads_product(r, (dscores, q, dk), tn, beta)?;
    let dv = plan.heads_view(b.dqkv, 3 * d, 2, (0, n));
    plan.heads_product(r, (scores, d_o, dv), tn, beta)
}

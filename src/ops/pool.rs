//! Max-pooling over pool neighbours, nearest upsampling and concatenation on the device
//! (`shaders/pool.wgsl`). The CPU reference is [`crate::cpu::pool`] (KEYS.md 5.3 and 3.3).
//!
//! - Max-pool: a ZERO row stands at the shadow index `Ns`, so a pooled row with a shadow entry
//!   is clipped at 0 per channel, as in the reference. The forward also writes the argmax
//!   (`[Nq, C]` u32, `Ns` where the shadow won); the backward inverts that matrix
//!   ([`neighbors::invert`] with stride `C`) and lets one invocation own each support row, so the
//!   scatter is a deterministic gather without atomics.
//! - Nearest upsampling uses column 0 of the upsample matrix only; its backward gathers through
//!   the inverted column ([`upsample_inverse`], computable once per pyramid level).
//! - Concatenation along channels is a strided block copy; along rows it is plain buffer copies.

use crate::gpu::{Access, DType, Kernel, Recorder, Shader, Tensor};
use crate::ops::neighbors::{self, Inverted};
use crate::{Error, Result};

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    width: u32,
    ns: u32,
    src_stride: u32,
    src_off: u32,
    dst_stride: u32,
    dst_off: u32,
    flags: u32,
    _pad: [u32; 3],
}

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const MAX_POOL: Kernel = Kernel {
    shader: Shader::Pool,
    entry: "max_pool",
    bindings: &[U, R, R, W, W],
    workgroup: 64,
};
const MAX_POOL_BACKWARD: Kernel = Kernel {
    shader: Shader::Pool,
    entry: "max_pool_backward",
    bindings: &[U, R, R, R, W],
    workgroup: 64,
};
const UPSAMPLE: Kernel = Kernel {
    shader: Shader::Pool,
    entry: "upsample",
    bindings: &[U, R, R, W],
    workgroup: 64,
};
const UPSAMPLE_BACKWARD: Kernel = Kernel {
    shader: Shader::Pool,
    entry: "upsample_backward",
    bindings: &[U, R, R, R, W],
    workgroup: 64,
};
const COPY_COLS: Kernel = Kernel {
    shader: Shader::Pool,
    entry: "copy_cols",
    bindings: &[U, R, W],
    workgroup: 64,
};

fn features(t: &Tensor, what: &str) -> Result<(usize, usize)> {
    match (t.shape(), t.dtype()) {
        (&[n, c], DType::F32) => Ok((n, c)),
        (s, d) => Err(Error::Invalid(format!(
            "{what} must be a 2-D f32 tensor [rows, C], got {s:?} {d:?}"
        ))),
    }
}

fn index_matrix(t: &Tensor, rows: usize, width: usize, what: &str) -> Result<()> {
    if width == 0 || t.len() < rows * width || t.dtype() != DType::U32 {
        return Err(Error::Invalid(format!(
            "{what}: a u32 matrix of {rows} x {width} (width > 0) is needed, got {:?} {:?}",
            t.shape(),
            t.dtype()
        )));
    }
    Ok(())
}

fn invocations(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::Invalid(format!("{what}: {n} invocations are too many")))
}

/// Record the max over the pool neighbours of each query: `x` is `[Ns, C]` (without the
/// shadow row), `pools` a `[>= Nq * width]` u32 matrix, `y` `[Nq, C]`. Returns the argmax
/// (`[Nq, C]` u32: the support row of each maximum, `Ns` where the zero shadow row won).
pub fn max_pool(
    r: &mut Recorder<'_>,
    x: &Tensor,
    pools: &Tensor,
    width: usize,
    y: &Tensor,
) -> Result<Tensor> {
    let (ns, c) = features(x, "max_pool input")?;
    let (nq, cy) = features(y, "max_pool output")?;
    if cy != c {
        return Err(Error::Invalid(format!(
            "max_pool: input has {c} channels, output {cy}"
        )));
    }
    index_matrix(pools, nq, width, "max_pool pools")?;
    let argmax = r.gpu().empty(&[nq, c], DType::U32)?;
    let p = Params {
        rows: nq as u32,
        cols: c as u32,
        width: width as u32,
        ns: ns as u32,
        ..Params::default()
    };
    let n = invocations(nq * c, "max_pool")?;
    let binds = [x.bind(), pools.bind(), y.bind(), argmax.bind()];
    r.dispatch(&MAX_POOL, &[], &p, &binds, n)?;
    Ok(argmax)
}

/// Record the max-pool backward: `dx[argmax] += dy` (`dy` `[Nq, C]`, `dx` `[Ns, C]`); maxima
/// taken by the shadow drop their gradient. With `accumulate` the result adds to `dx`.
pub fn max_pool_backward(
    r: &mut Recorder<'_>,
    argmax: &Tensor,
    dy: &Tensor,
    dx: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let (nq, c) = features(dy, "max_pool_backward dy")?;
    let (ns, cx) = features(dx, "max_pool_backward dx")?;
    if cx != c || argmax.shape() != [nq, c] || argmax.dtype() != DType::U32 {
        return Err(Error::Invalid(format!(
            "max_pool_backward: dy {:?}, dx {:?} and argmax {:?} {:?} disagree",
            dy.shape(),
            dx.shape(),
            argmax.shape(),
            argmax.dtype()
        )));
    }
    let inv = neighbors::invert(r, argmax, nq, c, ns)?;
    let p = Params {
        rows: ns as u32,
        cols: c as u32,
        flags: u32::from(accumulate),
        ..Params::default()
    };
    let n = invocations(ns, "max_pool_backward")?;
    let binds = [inv.entries.bind(), inv.start.bind(), dy.bind(), dx.bind()];
    r.dispatch(&MAX_POOL_BACKWARD, &[], &p, &binds, n)
}

/// Record nearest upsampling: `y[i] = x[upsamples[i, 0]]` (zero for a shadow); `x` is the
/// coarse `[Ns, C]`, `upsamples` a `[>= Nf * width]` u32 matrix, `y` `[Nf, C]`.
pub fn nearest_upsample(
    r: &mut Recorder<'_>,
    x: &Tensor,
    upsamples: &Tensor,
    width: usize,
    y: &Tensor,
) -> Result<()> {
    let (ns, c) = features(x, "nearest_upsample input")?;
    let (nf, cy) = features(y, "nearest_upsample output")?;
    if cy != c {
        return Err(Error::Invalid(format!(
            "nearest_upsample: input has {c} channels, output {cy}"
        )));
    }
    index_matrix(upsamples, nf, width, "nearest_upsample upsamples")?;
    let p = Params {
        rows: nf as u32,
        cols: c as u32,
        width: width as u32,
        ns: ns as u32,
        ..Params::default()
    };
    let n = invocations(nf * c, "nearest_upsample")?;
    let binds = [x.bind(), upsamples.bind(), y.bind()];
    r.dispatch(&UPSAMPLE, &[], &p, &binds, n)
}

/// Record the inversion of column 0 of an upsample matrix (`nf` rows of `width`) over `ns`
/// coarse points: what [`nearest_upsample_backward`] needs. It depends only on the pyramid, so
/// a training step can compute it once per level.
pub fn upsample_inverse(
    r: &mut Recorder<'_>,
    upsamples: &Tensor,
    nf: usize,
    width: usize,
    ns: usize,
) -> Result<Inverted> {
    index_matrix(upsamples, nf, width, "upsample_inverse upsamples")?;
    let column = r.gpu().empty(&[nf], DType::U32)?;
    copy_block(r, (upsamples, width, 0), (&column, 1, 0), (nf, 1), false)?;
    neighbors::invert(r, &column, nf, 1, ns)
}

/// Record the nearest-upsampling backward: `dx[s] = sum of dy[i]` over the fine rows whose
/// nearest coarse point is `s` (`inv` from [`upsample_inverse`], `dy` `[Nf, C]`, `dx`
/// `[Ns, C]`). With `accumulate` the result adds to `dx`.
pub fn nearest_upsample_backward(
    r: &mut Recorder<'_>,
    inv: &Inverted,
    dy: &Tensor,
    dx: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let (_, c) = features(dy, "nearest_upsample_backward dy")?;
    let (ns, cx) = features(dx, "nearest_upsample_backward dx")?;
    if cx != c || inv.start.len() != ns + 1 {
        return Err(Error::Invalid(format!(
            "nearest_upsample_backward: dy {:?}, dx {:?} and {} inverted supports disagree",
            dy.shape(),
            dx.shape(),
            inv.start.len().saturating_sub(1)
        )));
    }
    let p = Params {
        rows: ns as u32,
        cols: c as u32,
        flags: u32::from(accumulate),
        ..Params::default()
    };
    let n = invocations(ns * c, "nearest_upsample_backward")?;
    let binds = [inv.entries.bind(), inv.start.bind(), dy.bind(), dx.bind()];
    r.dispatch(&UPSAMPLE_BACKWARD, &[], &p, &binds, n)
}

/// Record a strided block copy of `rows x cols` elements: element `(i, k)` moves from
/// `src[i * src_stride + src_off + k]` to `dst[i * dst_stride + dst_off + k]` (bit copies of
/// any 4-byte type; with `accumulate`, an f32 add).
fn copy_block(
    r: &mut Recorder<'_>,
    (src, src_stride, src_off): (&Tensor, usize, usize),
    (dst, dst_stride, dst_off): (&Tensor, usize, usize),
    (rows, cols): (usize, usize),
    accumulate: bool,
) -> Result<()> {
    if rows * cols == 0 {
        return Ok(());
    }
    let last = |stride: usize, off: usize| (rows - 1) * stride + off + cols;
    if last(src_stride, src_off) > src.len() || last(dst_stride, dst_off) > dst.len() {
        return Err(Error::Invalid(format!(
            "copy of {rows} x {cols} out of range ({:?} -> {:?})",
            src.shape(),
            dst.shape()
        )));
    }
    let p = Params {
        rows: rows as u32,
        cols: cols as u32,
        src_stride: src_stride as u32,
        src_off: src_off as u32,
        dst_stride: dst_stride as u32,
        dst_off: dst_off as u32,
        flags: u32::from(accumulate),
        ..Params::default()
    };
    let n = invocations(rows * cols, "copy")?;
    r.dispatch(&COPY_COLS, &[], &p, &[src.bind(), dst.bind()], n)
}

/// Record the concatenation along channels `y = [a, b]` (`[N, Ca] ++ [N, Cb] -> [N, Ca + Cb]`;
/// the decoder puts the upsampled features first).
pub fn concat_channels(r: &mut Recorder<'_>, a: &Tensor, b: &Tensor, y: &Tensor) -> Result<()> {
    let (n, ca, cb) = concat_shapes(a, b, y)?;
    let c = ca + cb;
    copy_block(r, (a, ca, 0), (y, c, 0), (n, ca), false)?;
    copy_block(r, (b, cb, 0), (y, c, ca), (n, cb), false)
}

fn concat_shapes(a: &Tensor, b: &Tensor, y: &Tensor) -> Result<(usize, usize, usize)> {
    let (n, ca) = features(a, "concat first part")?;
    let (nb, cb) = features(b, "concat second part")?;
    let (ny, c) = features(y, "concat result")?;
    if n != nb || n != ny || c != ca + cb {
        return Err(Error::Invalid(format!(
            "concat: {:?} ++ {:?} does not make {:?}",
            a.shape(),
            b.shape(),
            y.shape()
        )));
    }
    Ok((n, ca, cb))
}

/// Record the backward of [`concat_channels`]: `dy` is split into `da` and `db`. With
/// `accumulate` the parts add to the existing gradients (a skip connection's features also feed
/// the next encoder block).
pub fn concat_channels_backward(
    r: &mut Recorder<'_>,
    dy: &Tensor,
    da: &Tensor,
    db: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let (n, ca, cb) = concat_shapes(da, db, dy)?;
    let c = ca + cb;
    copy_block(r, (dy, c, 0), (da, ca, 0), (n, ca), accumulate)?;
    copy_block(r, (dy, c, ca), (db, cb, 0), (n, cb), accumulate)
}

/// Record the concatenation along rows (tokens) of equally wide parts into `y`.
pub fn concat_rows(r: &mut Recorder<'_>, parts: &[&Tensor], y: &Tensor) -> Result<()> {
    let total: usize = parts.iter().map(|t| t.len()).sum();
    if total != y.len() {
        return Err(Error::Invalid(format!(
            "concat_rows: parts hold {total} elements, the result {:?}",
            y.shape()
        )));
    }
    let mut at = 0;
    for t in parts {
        r.copy(t, 0, y, at, t.len())?;
        at += t.len();
    }
    Ok(())
}

//! Matrix products `C[m, n] = op(A) op(B) (+ bias[n]) (+ beta * C)` and `nn.Linear` forward and
//! backward on top of them; the reference is [`crate::cpu::linear`].
//!
//! Three kernels compute the same product, chosen per adapter (SPEC.md section 9):
//! [`Variant::Subgroup`] for lavapipe (32x4 tiles shared by subgroup broadcast, vec4 loads
//! when the shapes allow them; [`Variant::SubgroupScalar`] is the same kernel with scalar loads
//! only, which ragged shapes get anyway),
//! [`Variant::Register`] for CPU adapters without subgroups, [`Variant::Tiled`] (workgroup-memory
//! tiles) for real GPUs. All take any sizes and either operand transposed; tensors past one
//! storage binding are processed in row chunks when `A` is not transposed.

use bytemuck::{Pod, Zeroable};

pub use crate::cpu::linear::Trans;
use crate::gpu::{Access, Caps, DType, Gpu, Kernel, Recorder, Shader, Tensor};
use crate::{Error, Result};

/// Which kernel computes a product.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    /// 32 rows x 4 columns per invocation, rows of `A` shared by `subgroupBroadcast`; needs
    /// subgroups of exactly 8 lanes (llvmpipe at 256 bits). Loads operands as vec4s when
    /// [`vec4_loads`] allows it, as scalars otherwise.
    Subgroup,
    /// [`Variant::Subgroup`] with scalar loads whatever the shapes: the fallback path on its own,
    /// for tests and benchmarks ([`Variant::best`] never picks it).
    SubgroupScalar,
    /// 16 x 4 register tiles, no workgroup memory: CPU adapters without subgroups.
    Register,
    /// 64 x 64 workgroup-memory tiles: real GPUs.
    Tiled,
}

impl Variant {
    /// Every variant, for tests and benchmarks.
    pub const ALL: [Variant; 4] = [
        Variant::Subgroup,
        Variant::SubgroupScalar,
        Variant::Register,
        Variant::Tiled,
    ];

    /// Short name for reports.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Subgroup => "subgroup",
            Variant::SubgroupScalar => "subgroup-scalar",
            Variant::Register => "register",
            Variant::Tiled => "tiled",
        }
    }

    /// Whether this variant can run on `gpu`.
    pub fn available(self, gpu: &Gpu) -> bool {
        match self {
            Variant::Subgroup | Variant::SubgroupScalar => {
                gpu.caps().subgroups && gpu.caps().subgroup_size == (8, 8)
            }
            Variant::Register | Variant::Tiled => true,
        }
    }

    /// The fastest variant for `gpu`: subgroup broadcast or register tiles on CPU adapters,
    /// workgroup-memory tiles on GPUs.
    pub fn best(gpu: &Gpu) -> Variant {
        if !gpu.is_cpu() {
            Variant::Tiled
        } else if Variant::Subgroup.available(gpu) {
            Variant::Subgroup
        } else {
            Variant::Register
        }
    }
}

/// How to form a product: operand transposes, optional bias and accumulation, and an optional
/// forced kernel.
#[derive(Clone, Copy, Debug)]
pub struct MatmulSpec<'a> {
    /// `A` is stored `[m, k]` ([`Trans::No`]) or `[k, m]` ([`Trans::Yes`]).
    pub ta: Trans,
    /// `B` is stored `[k, n]` ([`Trans::No`]) or `[n, k]` ([`Trans::Yes`]).
    pub tb: Trans,
    /// Added to every row of `C`, `[n]`.
    pub bias: Option<&'a Tensor>,
    /// `C = product + beta * C`; with 0 the old `C` is never read (poison or garbage is fine).
    pub beta: f32,
    /// Force a kernel (tests, benchmarks); `None` picks [`Variant::best`].
    pub variant: Option<Variant>,
}

impl Default for MatmulSpec<'_> {
    fn default() -> Self {
        MatmulSpec {
            ta: Trans::No,
            tb: Trans::No,
            bias: None,
            beta: 0.0,
            variant: None,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    beta: f32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SumParams {
    rows: u32,
    cols: u32,
    span: u32,
    _pad0: u32,
    beta: f32,
    _pad1: [u32; 3],
}

const PRODUCT_BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];

const SUBGROUP: Kernel = Kernel {
    shader: Shader::MatmulSubgroup,
    entry: "matmul_subgroup",
    bindings: PRODUCT_BINDINGS,
    workgroup: 64,
};
const SUBGROUP_VEC4: Kernel = Kernel {
    shader: Shader::MatmulSubgroup,
    entry: "matmul_subgroup_vec4",
    bindings: PRODUCT_BINDINGS,
    workgroup: 64,
};
const REGISTER: Kernel = Kernel {
    shader: Shader::Matmul,
    entry: "matmul_register",
    bindings: PRODUCT_BINDINGS,
    workgroup: 64,
};
const TILED: Kernel = Kernel {
    shader: Shader::Matmul,
    entry: "matmul_tiled",
    bindings: PRODUCT_BINDINGS,
    workgroup: 256,
};
const COLUMN_SUMS: Kernel = Kernel {
    shader: Shader::Matmul,
    entry: "column_sums",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 64,
};

/// Rows of `C` per subgroup tile / register tile / workgroup tile.
const SUBGROUP_ROWS: usize = 32;
const SUBGROUP_COLS: usize = 32;
const REGISTER_ROWS: usize = 16;
const TILED_SIZE: usize = 64;
/// Rows summed by one invocation in the first pass of [`column_sums`].
const SUM_SPAN: usize = 256;

fn matrix(t: &Tensor, what: &str) -> Result<(usize, usize)> {
    match (t.shape(), t.dtype()) {
        (&[r, c], DType::F32) => Ok((r, c)),
        (s, d) => Err(Error::Invalid(format!(
            "matmul: {what} must be a 2-D f32 tensor, got {s:?} {d:?}"
        ))),
    }
}

/// `(m, k, n)` of `op(A) op(B)`, checked against `C` and the bias.
fn dims(
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    spec: &MatmulSpec<'_>,
) -> Result<(usize, usize, usize)> {
    let (ar, ac) = matrix(a, "A")?;
    let (br, bc) = matrix(b, "B")?;
    let (m, k) = if spec.ta == Trans::Yes {
        (ac, ar)
    } else {
        (ar, ac)
    };
    let (k2, n) = if spec.tb == Trans::Yes {
        (bc, br)
    } else {
        (br, bc)
    };
    if k != k2 {
        return Err(Error::Invalid(format!(
            "matmul: op(A) is {m}x{k} but op(B) is {k2}x{n} (A {:?} {:?}, B {:?} {:?})",
            a.shape(),
            spec.ta,
            b.shape(),
            spec.tb
        )));
    }
    if matrix(c, "C")? != (m, n) {
        return Err(Error::Invalid(format!(
            "matmul: C is {:?}, the product is {m}x{n}",
            c.shape()
        )));
    }
    if let Some(bias) = spec.bias {
        if bias.len() != n || bias.dtype() != DType::F32 {
            return Err(Error::Invalid(format!(
                "matmul: bias is {:?} {:?}, expected {n} f32",
                bias.shape(),
                bias.dtype()
            )));
        }
    }
    Ok((m, k, n))
}

/// Whether the subgroup kernel may read both operands of an `op(A) [m, k] x op(B) [k, n]`
/// product as vec4s: each operand's rows (as stored) must hold a multiple of 4 floats, so that
/// every vec4 is aligned and lies inside one row. Row chunks of `A` then start at multiples of
/// 4 floats too. `k == 0` would bind fewer bytes than one vec4.
pub fn vec4_loads(m: usize, k: usize, n: usize, ta: Trans, tb: Trans) -> bool {
    let a_row = if ta == Trans::Yes { m } else { k };
    let b_row = if tb == Trans::Yes { k } else { n };
    k > 0 && a_row % 4 == 0 && b_row % 4 == 0
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// Row ranges `(start, len)` of an `[m, k] x [k, n]` product such that each range of `A` and
/// `C` fits one storage binding and starts at a bindable offset.
fn row_chunks(m: usize, k: usize, n: usize, caps: &Caps) -> Result<Vec<(usize, usize)>> {
    let limit = caps.max_storage_binding as usize;
    if m * k.max(n) * 4 <= limit {
        return Ok(vec![(0, m)]);
    }
    let align = (caps.storage_offset_alignment as usize).max(4);
    // Rows whose byte size is a multiple of the alignment, for A and for C at once.
    let step_a = align / gcd(align, k * 4);
    let step_c = align / gcd(align, n * 4);
    let step = step_a / gcd(step_a, step_c) * step_c;
    let most = limit / (k.max(n) * 4);
    let rows = most - most % step;
    if rows == 0 {
        return Err(Error::TooLarge {
            what: format!("a matmul row of {} floats", k.max(n)),
            bytes: (k.max(n) * 4) as u64,
            limit: caps.max_storage_binding,
            remedy: "this width cannot be bound on this device".into(),
        });
    }
    Ok((0..m).step_by(rows).map(|s| (s, rows.min(m - s))).collect())
}

/// Record `C = op(A) op(B) (+ bias) (+ beta * C)`. Shapes: `A` `[m, k]` (or `[k, m]`
/// transposed), `B` `[k, n]` (or `[n, k]`), `C` `[m, n]`, bias `[n]`; all f32, row-major.
pub fn matmul(
    r: &mut Recorder<'_>,
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    spec: MatmulSpec<'_>,
) -> Result<()> {
    let (m, k, n) = dims(a, b, c, &spec)?;
    let variant = spec.variant.unwrap_or_else(|| Variant::best(r.gpu()));
    if !variant.available(r.gpu()) {
        return Err(Error::Invalid(format!(
            "matmul: the {} kernel needs subgroups of 8 lanes, which {} does not offer",
            variant.name(),
            r.gpu().adapter().name
        )));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    let chunks = if spec.ta == Trans::No {
        row_chunks(m, k, n, r.gpu().caps())?
    } else {
        // Rows of a transposed A are not contiguous: bind whole (dispatch reports a too-large one).
        vec![(0, m)]
    };
    for (start, rows) in chunks {
        let params = Params {
            m: rows as u32,
            n: n as u32,
            k: k as u32,
            flags: u32::from(spec.bias.is_some()),
            beta: spec.beta,
            _pad: [0; 3],
        };
        let (a_bind, c_bind) = if spec.ta == Trans::No {
            (
                a.bind_range(start * k, rows * k),
                c.bind_range(start * n, rows * n),
            )
        } else {
            (a.bind(), c.bind())
        };
        // Without a bias the slot still needs a read-only buffer: A's own range serves.
        let bias = spec.bias.map_or(a_bind, Tensor::bind);
        let binds = [a_bind, b.bind(), bias, c_bind];
        let constants = [
            ("TA", u32::from(spec.ta == Trans::Yes)),
            ("TB", u32::from(spec.tb == Trans::Yes)),
        ];
        let variant = match variant {
            Variant::Subgroup if !vec4_loads(rows, k, n, spec.ta, spec.tb) => {
                Variant::SubgroupScalar
            }
            v => v,
        };
        launch(r, variant, &constants, &params, &binds, rows, n)?;
    }
    Ok(())
}

fn launch(
    r: &mut Recorder<'_>,
    variant: Variant,
    constants: &[(&'static str, u32)],
    params: &Params,
    binds: &[crate::gpu::Bind<'_>],
    m: usize,
    n: usize,
) -> Result<()> {
    let count = |x: usize| -> Result<u32> {
        u32::try_from(x)
            .map_err(|_| Error::Invalid(format!("matmul: {m}x{n} needs too many invocations")))
    };
    match variant {
        Variant::Subgroup | Variant::SubgroupScalar => {
            // One tile of 32 x 32 per subgroup of 8 invocations. Subgroup arrives here only
            // when vec4_loads holds (matmul falls back to SubgroupScalar otherwise).
            let kernel = if variant == Variant::Subgroup {
                &SUBGROUP_VEC4
            } else {
                &SUBGROUP
            };
            let tiles = m.div_ceil(SUBGROUP_ROWS) * n.div_ceil(SUBGROUP_COLS);
            r.dispatch(kernel, constants, params, binds, count(tiles * 8)?)
        }
        Variant::Register => {
            let tiles = m.div_ceil(REGISTER_ROWS) * n.div_ceil(4);
            r.dispatch(&REGISTER, constants, params, binds, count(tiles)?)
        }
        Variant::Tiled => {
            let max = r.gpu().caps().max_workgroups_per_dim as usize;
            let (x, y) = (n.div_ceil(TILED_SIZE), m.div_ceil(TILED_SIZE));
            if x > max || y > max {
                return Err(Error::Invalid(format!(
                    "matmul: {m}x{n} exceeds the tiled kernel's grid"
                )));
            }
            r.dispatch_groups(&TILED, constants, params, binds, [x as u32, y as u32, 1])
        }
    }
}

fn sums_pass(
    r: &mut Recorder<'_>,
    x: &Tensor,
    rows: usize,
    cols: usize,
    span: usize,
    out: &Tensor,
    beta: f32,
) -> Result<()> {
    let params = SumParams {
        rows: rows as u32,
        cols: cols as u32,
        span: span.max(1) as u32,
        _pad0: 0,
        beta,
        _pad1: [0; 3],
    };
    let blocks = rows.div_ceil(span.max(1)).max(1);
    r.dispatch(
        &COLUMN_SUMS,
        &[],
        &params,
        &[x.bind(), out.bind()],
        (blocks * cols) as u32,
    )
}

/// Record `out[j] = sum_i x[i, j] (+ beta * out[j])` for `x` `[rows, cols]` and `out` `[cols]`.
/// Deterministic: fixed row blocks summed in a fixed order, no atomics.
pub fn column_sums(r: &mut Recorder<'_>, x: &Tensor, out: &Tensor, beta: f32) -> Result<()> {
    let (rows, cols) = matrix(x, "x")?;
    if out.len() != cols || out.dtype() != DType::F32 {
        return Err(Error::Invalid(format!(
            "column_sums: out is {:?}, expected {cols} f32",
            out.shape()
        )));
    }
    if cols == 0 {
        return Ok(());
    }
    if rows <= SUM_SPAN {
        return sums_pass(r, x, rows, cols, rows, out, beta);
    }
    // Two passes keep every invocation's loop short and the grid wide.
    let blocks = rows.div_ceil(SUM_SPAN);
    let partial = r.gpu().empty(&[blocks, cols], DType::F32)?;
    sums_pass(r, x, rows, cols, SUM_SPAN, &partial, 0.0)?;
    sums_pass(r, &partial, blocks, cols, blocks, out, beta)
}

/// Record `nn.Linear` forward: `y[n, out] = x[n, in] W^T (+ bias)`, `W` stored `[out, in]`.
pub fn linear_forward(
    r: &mut Recorder<'_>,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
) -> Result<()> {
    let spec = MatmulSpec {
        tb: Trans::Yes,
        bias,
        ..MatmulSpec::default()
    };
    matmul(r, x, w, y, spec)
}

/// Where [`linear_backward`] writes its gradients.
#[derive(Clone, Copy, Debug)]
pub struct LinearGradients<'a> {
    /// `dL/dx`, `[n, in]`; `None` when the input needs no gradient.
    pub dx: Option<&'a Tensor>,
    /// `dL/dW`, `[out, in]`.
    pub dw: &'a Tensor,
    /// `dL/db`, `[out]`; `None` for a layer without bias.
    pub db: Option<&'a Tensor>,
    /// Add to the existing gradients (sums over several uses) instead of overwriting them.
    pub accumulate: bool,
}

/// Record `nn.Linear` backward: `dx = dy W`, `dW = dy^T x`, `db = column sums of dy`.
pub fn linear_backward(
    r: &mut Recorder<'_>,
    x: &Tensor,
    w: &Tensor,
    dy: &Tensor,
    grads: &LinearGradients<'_>,
) -> Result<()> {
    let beta = if grads.accumulate { 1.0 } else { 0.0 };
    if let Some(dx) = grads.dx {
        let spec = MatmulSpec {
            beta,
            ..MatmulSpec::default()
        };
        matmul(r, dy, w, dx, spec)?;
    }
    let spec = MatmulSpec {
        ta: Trans::Yes,
        beta,
        ..MatmulSpec::default()
    };
    matmul(r, dy, x, grads.dw, spec)?;
    if let Some(db) = grads.db {
        column_sums(r, dy, db, beta)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn caps(limit: u64, align: u32) -> Caps {
        Caps {
            max_storage_binding: limit,
            max_buffer: limit * 16,
            storage_offset_alignment: align,
            max_workgroups_per_dim: 65535,
            max_invocations_per_workgroup: 1024,
            max_workgroup_storage: 32768,
            max_storage_buffers_per_stage: 8,
            subgroups: false,
            subgroup_size: (8, 8),
            f32_atomics: false,
            f16: false,
            timestamps: false,
        }
    }

    #[test]
    fn row_chunks_fit_the_binding_and_stay_aligned() {
        for &(m, k, n) in &[
            (10_000usize, 1024usize, 4096usize),
            (1000, 7, 33),
            (65, 1, 1),
            (3, 100, 5),
        ] {
            let c = caps(64 * 1024, 256);
            let chunks = row_chunks(m, k, n, &c).unwrap();
            let mut next = 0;
            for &(s, len) in &chunks {
                assert_eq!(s, next, "{m}x{k}x{n}: chunks must tile the rows");
                assert!(
                    len > 0 && len * k.max(n) * 4 <= 64 * 1024,
                    "{m}x{k}x{n}: {len} rows too many"
                );
                assert_eq!(s * k * 4 % 256, 0, "{m}x{k}x{n}: A offset misaligned");
                assert_eq!(s * n * 4 % 256, 0, "{m}x{k}x{n}: C offset misaligned");
                next = s + len;
            }
            assert_eq!(next, m);
        }
    }

    #[test]
    fn a_row_wider_than_a_binding_is_an_error() {
        assert!(matches!(
            row_chunks(4, 100, 100, &caps(256, 256)),
            Err(Error::TooLarge { .. })
        ));
    }
}

//! Matrix products `C[m, n] = op(A) op(B) (+ bias[n]) (+ beta * C)` and `nn.Linear` forward and
//! backward on top of them; the reference is [`crate::cpu::linear`].
//!
//! Three kernels compute the same product, chosen per adapter (SPEC.md section 9):
//! [`Variant::Subgroup`] for lavapipe (32x4 tiles shared by subgroup broadcast, vec4 loads
//! when the shapes allow them and vec4 stores when `C` does too; [`Variant::SubgroupScalar`] is
//! the same kernel with scalar loads and stores only, which ragged shapes get anyway),
//! [`Variant::Register`] for CPU adapters without subgroups of 4 or 8, [`Variant::Tiled`]
//! (workgroup-memory tiles) for real GPUs. All take any sizes and either operand transposed; tensors past one
//! storage binding are processed in row chunks when `A` is not transposed.
//!
//! [`matmul_batched`] runs the same kernels on strided [`View`]s of tensors (a row stride and a
//! first element per operand) and computes a batch of equally shaped products in one dispatch,
//! each operand advancing by its own batch stride: the attention heads read their slices of the
//! packed `[N, 3d]` projection in place and write theirs of the head outputs, with no copies
//! and one dispatch for all heads.

use bytemuck::{Pod, Zeroable};

pub use crate::cpu::linear::Trans;
use crate::gpu::{Access, Caps, DType, Gpu, Kernel, Recorder, Shader, Tensor};
use crate::{Error, Result};

/// Which kernel computes a product.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    /// 32 rows x 4 columns per invocation, rows of `A` shared by `subgroupBroadcast`;
    /// needs subgroups of exactly 8 or 4 lanes (llvmpipe at 256 or 128 bits:
    /// [`subgroup_lanes`]). Loads operands as vec4s when [`vec4_loads`] allows it (and
    /// strides and offsets are multiples of 4), as scalars otherwise; writes `C` as
    /// vec4s when its width, stride and offset are multiples of 4.
    Subgroup,
    /// [`Variant::Subgroup`] with scalar loads whatever the shapes: the fallback path on its own,
    /// for tests and benchmarks ([`Variant::best`] never picks it).
    SubgroupScalar,
    /// 16 x 4 register tiles, no workgroup memory: CPU adapters without subgroups of 4 or 8.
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
            Variant::Subgroup | Variant::SubgroupScalar => subgroup_lanes(gpu.caps()).is_some(),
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

/// The lanes of the subgroup kernels' tiles on an adapter with `caps`: its subgroup size where
/// that is fixed at 8 (llvmpipe's default 256 bits) or 4 (128 bits: aarch64, or x86 without
/// AVX2), `None` otherwise (no subgroups, or other or varying sizes, as on GPUs).
pub fn subgroup_lanes(caps: &Caps) -> Option<u32> {
    match caps.subgroup_size {
        (8, 8) | (4, 4) if caps.subgroups => Some(caps.subgroup_size.0),
        _ => None,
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

/// The uniform block of `shaders/matmul.wgsl` and `shaders/matmul_subgroup.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    beta: f32,
    batch: u32,
    _pad0: [u32; 2],
    /// Row strides of A, B, C (then one pad word).
    ld: [u32; 4],
    /// First elements of product 0 in A, B, C.
    off: [u32; 4],
    /// Distances between consecutive products in A, B, C.
    batch_stride: [u32; 4],
}

/// A matrix inside a tensor: `rows x cols` as stored (before any transpose), element `(i, j)`
/// at `offset + i * stride + j`; in a batch, product `p` reads (or writes) the same matrix
/// `p * batch_stride` elements further on.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    /// The tensor the matrix lives in (f32, any shape).
    pub tensor: &'a Tensor,
    /// Stored rows.
    pub rows: usize,
    /// Stored columns (at most `stride` unless there is a single row).
    pub cols: usize,
    /// Elements from one row to the next.
    pub stride: usize,
    /// First element.
    pub offset: usize,
    /// Elements from one product of a batch to the next.
    pub batch_stride: usize,
}

impl<'a> View<'a> {
    /// The whole of a 2-D tensor.
    pub fn dense(tensor: &'a Tensor) -> Result<View<'a>> {
        let (rows, cols) = matrix(tensor, "a dense view")?;
        Ok(View::strided(tensor, rows, cols, cols, 0))
    }

    /// `rows x cols` from element `offset`, rows `stride` apart (batch stride 0).
    pub fn strided(
        tensor: &'a Tensor,
        rows: usize,
        cols: usize,
        stride: usize,
        offset: usize,
    ) -> View<'a> {
        View {
            tensor,
            rows,
            cols,
            stride,
            offset,
            batch_stride: 0,
        }
    }

    /// The same view, product `p` of a batch `p * batch_stride` elements further on.
    pub fn batched(self, batch_stride: usize) -> View<'a> {
        View {
            batch_stride,
            ..self
        }
    }

    /// Checks the dtype and that all `batch` matrices lie inside the tensor.
    fn check(&self, batch: usize, what: &str) -> Result<()> {
        if self.tensor.dtype() != DType::F32 {
            return Err(Error::Invalid(format!(
                "matmul: {what} must be f32, got {:?}",
                self.tensor.dtype()
            )));
        }
        if self.rows > 1 && self.cols > self.stride {
            return Err(Error::Invalid(format!(
                "matmul: {what} rows of {} overlap at stride {}",
                self.cols, self.stride
            )));
        }
        if self.rows == 0 || self.cols == 0 || batch == 0 {
            return Ok(());
        }
        let end = self.offset
            + (batch - 1) * self.batch_stride
            + (self.rows - 1) * self.stride
            + self.cols;
        if end > self.tensor.len() {
            return Err(Error::Invalid(format!(
                "matmul: {what} ({} x {} at offset {}, stride {}, {batch} products {} apart) \
                 ends at element {end} of a tensor of {}",
                self.rows,
                self.cols,
                self.offset,
                self.stride,
                self.batch_stride,
                self.tensor.len()
            )));
        }
        Ok(())
    }
}

/// The index geometry of one dispatch: sizes, batch, and per operand (A, B, C) the row stride,
/// first element and batch stride, relative to the bound ranges.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    m: usize,
    k: usize,
    n: usize,
    batch: usize,
    ld: [usize; 3],
    off: [usize; 3],
    batch_stride: [usize; 3],
}

impl Geometry {
    /// A dense product of one matrix per operand.
    fn dense(m: usize, k: usize, n: usize, ta: Trans, tb: Trans) -> Geometry {
        let lda = if ta == Trans::Yes { m } else { k };
        let ldb = if tb == Trans::Yes { k } else { n };
        Geometry {
            m,
            k,
            n,
            batch: 1,
            ld: [lda, ldb, n],
            off: [0; 3],
            batch_stride: [0; 3],
        }
    }

    /// Whether operand `which` (0 A, 1 B, 2 C), stored as `rows` rows of `contiguous`
    /// elements and bound with `len` elements, can be read (or written) as aligned vec4s:
    /// offset, row stride, batch stride and bound length in whole vec4s, and rows either a
    /// whole number of vec4s or padded to one inside the binding (after every row of every
    /// product: the kernel reads, and for C writes back, that padding).
    fn quads(&self, which: usize, rows: usize, contiguous: usize, len: usize) -> bool {
        let quad = |x: usize| x.is_multiple_of(4);
        let aligned = quad(self.ld[which])
            && quad(self.off[which])
            && quad(self.batch_stride[which])
            && quad(len);
        if !aligned || rows == 0 || contiguous == 0 {
            return aligned;
        }
        let padded_end = self.off[which]
            + (self.batch - 1) * self.batch_stride[which]
            + (rows - 1) * self.ld[which]
            + contiguous.next_multiple_of(4);
        quad(contiguous) || padded_end <= len
    }

    /// Whether the vec4 kernel may read A and B (bound with `a_len`, `b_len` elements): each
    /// read along its contiguous length ([`Geometry::quads`]), and `k > 0` (a product over
    /// nothing binds less than a vec4).
    fn vec4(&self, ta: Trans, tb: Trans, a_len: usize, b_len: usize) -> bool {
        let (m, k, n) = (self.m, self.k, self.n);
        let a = if ta == Trans::Yes { (k, m) } else { (m, k) };
        let b = if tb == Trans::Yes { (n, k) } else { (k, n) };
        k > 0 && self.quads(0, a.0, a.1, a_len) && self.quads(1, b.0, b.1, b_len)
    }

    /// Whether the vec4 kernel may also write C (bound with `c_len` elements) as vec4s
    /// ([`Geometry::quads`]); a ragged `n` needs no bias, whose vec4 view would be short.
    fn vec4_store(&self, c_len: usize, bias: bool) -> bool {
        (self.n.is_multiple_of(4) || !bias) && self.quads(2, self.m, self.n, c_len)
    }

    fn params(&self, spec: &MatmulSpec<'_>) -> Result<Params> {
        let u = |x: usize| {
            u32::try_from(x)
                .map_err(|_| Error::Invalid(format!("matmul: an index of {x} exceeds 32 bits")))
        };
        let three = |v: [usize; 3]| -> Result<[u32; 4]> { Ok([u(v[0])?, u(v[1])?, u(v[2])?, 0]) };
        Ok(Params {
            m: u(self.m)?,
            n: u(self.n)?,
            k: u(self.k)?,
            flags: u32::from(spec.bias.is_some()),
            beta: spec.beta,
            batch: u(self.batch)?,
            _pad0: [0; 2],
            ld: three(self.ld)?,
            off: three(self.off)?,
            batch_stride: three(self.batch_stride)?,
        })
    }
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

/// The subgroup kernel's entry point with a workgroup of `lanes` (one subgroup).
const fn subgroup_kernel(entry: &'static str, lanes: u32) -> Kernel {
    Kernel {
        shader: Shader::MatmulSubgroup,
        entry,
        bindings: PRODUCT_BINDINGS,
        workgroup: lanes,
    }
}
/// Scalar loads and stores, vec4 loads, vec4 loads and stores; for 8 lanes, then for 4.
const SUBGROUP_8: [Kernel; 3] = [
    subgroup_kernel("matmul_subgroup", 8),
    subgroup_kernel("matmul_subgroup_vec4", 8),
    subgroup_kernel("matmul_subgroup_vec4_store", 8),
];
const SUBGROUP_4: [Kernel; 3] = [
    subgroup_kernel("matmul_subgroup", 4),
    subgroup_kernel("matmul_subgroup_vec4", 4),
    subgroup_kernel("matmul_subgroup_vec4_store", 4),
];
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

/// Rows of `C` per subgroup tile (its columns: 4 per lane) / register tile / workgroup tile.
const SUBGROUP_ROWS: usize = 32;
const REGISTER_ROWS: usize = 16;
const TILED_SIZE: usize = 64;
/// Rows summed by one invocation in the first pass of [`column_sums`].
const SUM_SPAN: usize = 256;
/// Up to this many rows [`column_sums`] takes one pass: the attention head's token counts at the
/// tiny preset (a few hundred) then cost one dispatch per bias gradient, not two, and a lane's
/// loop stays short.
const ONE_PASS_ROWS: usize = 1024;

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
    check_bias(spec, n)?;
    Ok((m, k, n))
}

fn check_bias(spec: &MatmulSpec<'_>, n: usize) -> Result<()> {
    if let Some(bias) = spec.bias {
        if bias.len() != n || bias.dtype() != DType::F32 {
            return Err(Error::Invalid(format!(
                "matmul: bias is {:?} {:?}, expected {n} f32",
                bias.shape(),
                bias.dtype()
            )));
        }
    }
    Ok(())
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

/// The variant that runs: `spec`'s or the adapter's best, checked against the adapter.
fn pick_variant(r: &Recorder<'_>, spec: &MatmulSpec<'_>) -> Result<Variant> {
    let variant = spec.variant.unwrap_or_else(|| Variant::best(r.gpu()));
    if !variant.available(r.gpu()) {
        return Err(Error::Invalid(format!(
            "matmul: the {} kernel needs subgroups of 8 lanes, which {} does not offer",
            variant.name(),
            r.gpu().adapter().name
        )));
    }
    Ok(variant)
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
    let variant = pick_variant(r, &spec)?;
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
        let (a_bind, a_len, c_bind) = if spec.ta == Trans::No {
            (
                a.bind_range(start * k, rows * k),
                rows * k,
                c.bind_range(start * n, rows * n),
            )
        } else {
            (a.bind(), a.len(), c.bind())
        };
        let geometry = Geometry::dense(rows, k, n, spec.ta, spec.tb);
        let binds = [a_bind, b.bind(), c_bind];
        launch(
            r,
            variant,
            &geometry,
            &spec,
            binds,
            [a_len, b.len(), rows * n],
        )?;
    }
    Ok(())
}

/// Record `batch` products `C_p = op(A_p) op(B_p) (+ bias) (+ beta * C_p)` in one dispatch,
/// where `X_p` is the view `x` moved on by `p * x.batch_stride` elements. The views' stored
/// shapes follow [`matmul`]'s (`A` `[m, k]` or `[k, m]` with [`Trans::Yes`], and so on); the
/// tensors are bound whole, so each must fit one storage binding. The products' `C`s must not
/// overlap one another or `A`, `B` (not checked).
pub fn matmul_batched(
    r: &mut Recorder<'_>,
    a: View<'_>,
    b: View<'_>,
    c: View<'_>,
    batch: usize,
    spec: MatmulSpec<'_>,
) -> Result<()> {
    let (m, k) = if spec.ta == Trans::Yes {
        (a.cols, a.rows)
    } else {
        (a.rows, a.cols)
    };
    let (k2, n) = if spec.tb == Trans::Yes {
        (b.cols, b.rows)
    } else {
        (b.rows, b.cols)
    };
    if k != k2 || (c.rows, c.cols) != (m, n) {
        return Err(Error::Invalid(format!(
            "matmul: op(A) is {m}x{k}, op(B) {k2}x{n}, C {}x{} (A {:?}, B {:?})",
            c.rows, c.cols, spec.ta, spec.tb
        )));
    }
    for (v, what) in [(&a, "A"), (&b, "B"), (&c, "C")] {
        v.check(batch, what)?;
    }
    check_bias(&spec, n)?;
    let variant = pick_variant(r, &spec)?;
    if m == 0 || n == 0 || batch == 0 {
        return Ok(());
    }
    let geometry = Geometry {
        m,
        k,
        n,
        batch,
        ld: [a.stride, b.stride, c.stride],
        off: [a.offset, b.offset, c.offset],
        batch_stride: [a.batch_stride, b.batch_stride, c.batch_stride],
    };
    let binds = [a.tensor.bind(), b.tensor.bind(), c.tensor.bind()];
    launch(
        r,
        variant,
        &geometry,
        &spec,
        binds,
        [a.tensor.len(), b.tensor.len(), c.tensor.len()],
    )
}

/// Record one dispatch of `variant` over `g`, with `[A, B, C]` bound as `binds` (`lens`: their
/// bound elements, for the vec4 rules).
fn launch(
    r: &mut Recorder<'_>,
    variant: Variant,
    g: &Geometry,
    spec: &MatmulSpec<'_>,
    [a, b, c]: [crate::gpu::Bind<'_>; 3],
    [a_len, b_len, c_len]: [usize; 3],
) -> Result<()> {
    let params = g.params(spec)?;
    // Without a bias the slot still needs a read-only buffer: A's own range serves.
    let bias = spec.bias.map_or(a, Tensor::bind);
    let binds = [a, b, bias, c];
    let constants = [
        ("TA", u32::from(spec.ta == Trans::Yes)),
        ("TB", u32::from(spec.tb == Trans::Yes)),
    ];
    let (m, n) = (g.m, g.n);
    let count = |x: usize| -> Result<u32> {
        u32::try_from(x)
            .map_err(|_| Error::Invalid(format!("matmul: {m}x{n} needs too many invocations")))
    };
    match variant {
        Variant::Subgroup | Variant::SubgroupScalar => {
            // One tile of 32 x (4 x lanes) per subgroup; vec4 loads (and stores) where the
            // shapes, strides and offsets allow them, scalar ones otherwise.
            let lanes = subgroup_lanes(r.gpu().caps()).ok_or_else(|| {
                Error::Invalid("matmul: the subgroup kernel needs subgroups of 4 or 8".into())
            })?;
            let vec4 = variant == Variant::Subgroup && g.vec4(spec.ta, spec.tb, a_len, b_len);
            let kernels = if lanes == 8 { &SUBGROUP_8 } else { &SUBGROUP_4 };
            let kernel = match (vec4, g.vec4_store(c_len, spec.bias.is_some())) {
                (true, true) => &kernels[2],
                (true, false) => &kernels[1],
                (false, _) => &kernels[0],
            };
            let constants = [constants[0], constants[1], ("LANES", lanes)];
            let cols = 4 * lanes as usize;
            let tiles = m.div_ceil(SUBGROUP_ROWS) * n.div_ceil(cols) * g.batch;
            r.dispatch(
                kernel,
                &constants,
                &params,
                &binds,
                count(tiles * lanes as usize)?,
            )
        }
        Variant::Register => {
            let tiles = m.div_ceil(REGISTER_ROWS) * n.div_ceil(4) * g.batch;
            r.dispatch(&REGISTER, &constants, &params, &binds, count(tiles)?)
        }
        Variant::Tiled => {
            let max = r.gpu().caps().max_workgroups_per_dim as usize;
            let (x, y) = (n.div_ceil(TILED_SIZE), m.div_ceil(TILED_SIZE));
            if x > max || y > max || g.batch > max {
                return Err(Error::Invalid(format!(
                    "matmul: {} products of {m}x{n} exceed the tiled kernel's grid",
                    g.batch
                )));
            }
            let groups = [x as u32, y as u32, g.batch as u32];
            r.dispatch_groups(&TILED, &constants, &params, &binds, groups)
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
    if rows <= ONE_PASS_ROWS {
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

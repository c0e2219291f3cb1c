//! Radius neighbours on the device (`shaders/neighbors.wgsl`, after the bindings and row
//! building it shares with the subgroup kernel in `shaders/neighbors_common.wgsl`): for each
//! query, the supports of its cloud with `d < r`, nearest first (ties by index), truncated to
//! a limit and padded with the shadow index. The CPU reference is [`crate::cpu::neighbors`].
//!
//! Two kernels give the same rows bit for bit (SPEC.md section 9): [`Variant::Subgroup`] for CPU
//! adapters with subgroups of 8 (the lanes of a subgroup are neighbouring queries and share
//! every candidate they load by `subgroupBroadcast`), [`Variant::Portable`] (one invocation per
//! query, on its own) for GPUs and devices without subgroups.
//!
//! [`nearest_grid`] is the nearest-only search of upsampling (the portable file's
//! `nearest_query`): rows of one whose count is only 0 or 1, so it skips every cell farther than
//! the best support found so far (the reference is [`crate::cpu::neighbors::nearest_neighbors`]).

use crate::gpu::{Access, Bind, Chunk, DType, Gpu, Kernel, Recorder, Shader, Tensor};
use crate::ops::voxel::{bin, cells_bound, Cells, Points};
use crate::{Error, Result};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    q_cap: u32,
    limit: u32,
    radius2: f32,
    inv_r: f32,
    q_base: u32,
    q_len: u32,
    /// Entries per cloud of the dense cell table (0: no table, binary search).
    table_stride: u32,
    /// Subgroup kernel only: 1 when the queries are the supports, taken in cell order.
    self_query: u32,
    /// Always 1.0 (`dist2` in `shaders/neighbors_common.wgsl`).
    one: f32,
    _pad: [u32; 3],
}

const U: Access = Access::Uniform;
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

const QUERY: Kernel = Kernel {
    shader: Shader::Neighbors,
    entry: "radius_query",
    bindings: &[U, R, R, R, R, R, R, R, R, R, W, W, W, R],
    workgroup: 64,
};
const NEAREST: Kernel = Kernel {
    shader: Shader::Neighbors,
    entry: "nearest_query",
    bindings: &[U, R, R, R, R, R, R, R, R, R, W, W, W, R],
    workgroup: 64,
};
const QUERY_SUBGROUP: Kernel = Kernel {
    shader: Shader::NeighborsSubgroup,
    entry: "radius_query_subgroup",
    bindings: &[U, R, R, R, R, R, R, R, R, R, W, W, W, R],
    workgroup: 64,
};

/// Which kernel runs a radius search; both give the same rows bit for bit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    /// Candidates shared across the 8 lanes of a subgroup (queries in cell order); needs
    /// subgroups of exactly 8 lanes (llvmpipe at 256 bits).
    Subgroup,
    /// One invocation per query, loading its own candidates: GPUs and any device.
    Portable,
}

impl Variant {
    /// Every variant, for tests and benchmarks.
    pub const ALL: [Variant; 2] = [Variant::Subgroup, Variant::Portable];

    /// Short name for reports (and for `AEGIS_NEIGHBORS`).
    pub fn name(self) -> &'static str {
        match self {
            Variant::Subgroup => "subgroup",
            Variant::Portable => "portable",
        }
    }

    /// Whether this variant can run on `gpu`.
    pub fn available(self, gpu: &Gpu) -> bool {
        match self {
            Variant::Subgroup => gpu.caps().subgroups && gpu.caps().subgroup_size == (8, 8),
            Variant::Portable => true,
        }
    }

    /// The variant forced by `AEGIS_NEIGHBORS=portable|subgroup` (for comparing the two in
    /// one process), if that names one `gpu` offers.
    fn forced(gpu: &Gpu) -> Option<Variant> {
        let name = std::env::var("AEGIS_NEIGHBORS").ok()?;
        Variant::ALL
            .into_iter()
            .find(|x| x.name() == name && x.available(gpu))
    }

    /// The variant for `gpu` (unless forced): the subgroup kernel on CPU adapters that have
    /// it, else the portable one.
    pub fn best(gpu: &Gpu) -> Variant {
        Variant::forced(gpu).unwrap_or(if gpu.is_cpu() && Variant::Subgroup.available(gpu) {
            Variant::Subgroup
        } else {
            Variant::Portable
        })
    }

    /// The variant [`search_grid`] uses for one search (unless forced). The subgroup kernel
    /// pays where the lanes of a subgroup are neighbouring queries: `cell_order` self searches
    /// (the queries are the supports and the matrix fits one binding, so they are taken in the
    /// supports' cell order). Otherwise the queries come in their own order and the portable
    /// kernel was faster on llvmpipe (BENCHMARKS.md): pool searches (coarse queries, a finer
    /// level's cells) spread a subgroup over many cells, upsampling (rows of one: nothing to
    /// sort, so the shared loads are most of what the subgroup kernel saves, and one load per
    /// candidate left little to save; the pyramid's upsampling now uses [`nearest_grid`]) and
    /// queries in random order (about 3x slower).
    pub fn for_search(gpu: &Gpu, cell_order: bool) -> Variant {
        if let Some(v) = Variant::forced(gpu) {
            return v;
        }
        match Variant::best(gpu) {
            Variant::Subgroup if cell_order => Variant::Subgroup,
            _ => Variant::Portable,
        }
    }
}

/// Whether a search's queries are its supports (the same tensors).
fn same_points(queries: &Points, supports: &Points) -> bool {
    std::sync::Arc::ptr_eq(&queries.xyz.buffer, &supports.xyz.buffer)
        && std::sync::Arc::ptr_eq(&queries.count.buffer, &supports.count.buffer)
}

/// Whether the subgroup kernel can take a search's queries in the supports' cell order: a
/// self search whose matrix fits one storage binding (its rows are then written anywhere).
fn cell_order(gpu: &Gpu, queries: &Points, supports: &Points, limit: usize) -> bool {
    same_points(queries, supports)
        && (queries.cap.max(1) * limit * 4) as u64 <= gpu.caps().max_storage_binding
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PrepParams {
    n: u32,
    clouds: u32,
    _pad: [u32; 2],
}

const SORT_POINTS: Kernel = Kernel {
    shader: Shader::Neighbors,
    entry: "sort_points",
    bindings: &[U, R, R, R, W],
    workgroup: 64,
};
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct TableParams {
    cap: u32,
    stride: u32,
    _pad: [u32; 2],
}

const CELL_TABLE: Kernel = Kernel {
    shader: Shader::Neighbors,
    entry: "cell_table",
    bindings: &[U, R, R, R, R, R, W],
    workgroup: 64,
};
/// Dense cell tables are built when they hold at most this many entries per support slot (or
/// 2^16 in all), and at most `TABLE_MAX` (64 MiB): a sparse scene (surfaces in a large box)
/// keeps the binary search over the runs rather than a table mostly of empty cells.
const TABLE_PER_POINT: usize = 16;
const TABLE_MAX: usize = 1 << 24;
const CLOUD_RUNS: Kernel = Kernel {
    shader: Shader::Neighbors,
    entry: "cloud_run_ranges",
    bindings: &[U, R, R, R, R, W],
    workgroup: 64,
};

/// A neighbour matrix on the device.
#[derive(Clone, Debug)]
pub struct Neighbors {
    /// Row width (the limit); 0 for a count-only search.
    pub width: usize,
    /// `[q_cap * width]` u32 support indices; the shadow index is the number of supports.
    pub index: Tensor,
    /// `[q_cap]` u32: neighbours within the radius before truncation.
    pub count: Tensor,
    /// Grid of the supports' cells (overflow flags).
    pub grid: Tensor,
}

/// The binding of rows `c` of a `[rows * limit]` matrix (the whole tensor when counting only).
fn rows(t: &Tensor, c: Chunk, limit: usize) -> Bind<'_> {
    if limit == 0 {
        t.bind()
    } else {
        t.bind_range(c.start * limit, c.len * limit)
    }
}

/// Supports binned into cells of side `radius` for repeated radius searches: the pyramid
/// searches each level's supports twice with the same radius (conv and pool neighbours), and
/// binning (a radix sort) costs as much as a search.
#[derive(Clone, Debug)]
pub struct SupportGrid {
    cells: Cells,
    /// `[4 * cap]` u32 per support in cell order: the bits of x, y, z and its index.
    sorted: Tensor,
    /// `[3 * clouds]` first run, end run, end point per cloud.
    cloud_runs: Tensor,
    /// Dense per-cloud table `[clouds * (stride + 1)]`: for every cell key, the first sorted
    /// support whose cell key is >= it, so a row of cells is one range found by two loads
    /// instead of a binary search; built when the supports' extent bounds the grid to a modest
    /// size.
    table: Option<(Tensor, usize)>,
    radius: f32,
    clouds: usize,
}

/// Record the dense cell table of `cells` (`stride` keys per cloud), or `None` when the grid
/// has no host bound or the table would be large.
fn cell_table(
    r: &mut Recorder<'_>,
    supports: &Points,
    cells: &Cells,
    radius: f32,
) -> Result<Option<(Tensor, usize)>> {
    let Some(stride) = cells_bound(supports.extent, radius) else {
        return Ok(None);
    };
    let stride = stride as usize;
    let entries = (stride + 1).saturating_mul(supports.clouds.max(1));
    let most = (TABLE_PER_POINT * supports.cap).clamp(1 << 16, TABLE_MAX);
    if entries > most || stride >= u32::MAX as usize {
        return Ok(None);
    }
    let gpu = r.gpu();
    let table = gpu.zeros(&[entries], DType::U32)?;
    let p = TableParams {
        cap: supports.cap as u32,
        stride: stride as u32,
        _pad: [0; 2],
    };
    r.dispatch_counted(
        &CELL_TABLE,
        &[],
        &p,
        &[
            cells.runs.bind(),
            cells.run_cloud.bind(),
            cells.key.bind(),
            cells.start.bind(),
            supports.count.bind(),
            table.bind(),
        ],
        &cells.runs,
        0,
        supports.cap as u32,
    )?;
    Ok(Some((table, stride)))
}

/// Record the binning of `supports` for searches of radius `radius`.
pub fn support_grid(r: &mut Recorder<'_>, supports: &Points, radius: f32) -> Result<SupportGrid> {
    let cells = bin(r, supports, radius)?;
    let gpu = r.gpu();
    let prep = PrepParams {
        n: supports.cap as u32,
        clouds: supports.clouds as u32,
        _pad: [0; 2],
    };
    let sorted = gpu.zeros(&[4 * supports.cap.max(1)], DType::U32)?;
    r.dispatch_counted(
        &SORT_POINTS,
        &[],
        &prep,
        &[
            supports.count.bind(),
            cells.order.bind(),
            supports.xyz.bind(),
            sorted.bind(),
        ],
        &supports.count,
        0,
        supports.cap as u32,
    )?;
    let cloud_runs = gpu.zeros(&[3 * supports.clouds.max(1)], DType::U32)?;
    r.dispatch_counted(
        &CLOUD_RUNS,
        &[],
        &prep,
        &[
            cells.runs.bind(),
            cells.run_cloud.bind(),
            cells.start.bind(),
            supports.count.bind(),
            cloud_runs.bind(),
        ],
        &cells.runs,
        0,
        supports.cap as u32,
    )?;
    let table = cell_table(r, supports, &cells, radius)?;
    Ok(SupportGrid {
        cells,
        sorted,
        cloud_runs,
        table,
        radius,
        clouds: supports.clouds,
    })
}

/// Record a radius search of `queries` among `supports` (same clouds, same order).
/// `limit` = 0 only counts.
pub fn radius_search(
    r: &mut Recorder<'_>,
    queries: &Points,
    supports: &Points,
    radius: f32,
    limit: usize,
) -> Result<Neighbors> {
    let ordered = cell_order(r.gpu(), queries, supports, limit);
    let variant = Variant::for_search(r.gpu(), ordered);
    radius_search_with(r, queries, supports, radius, limit, variant)
}

/// [`radius_search`] with the kernel chosen by the caller.
pub fn radius_search_with(
    r: &mut Recorder<'_>,
    queries: &Points,
    supports: &Points,
    radius: f32,
    limit: usize,
    variant: Variant,
) -> Result<Neighbors> {
    let grid = support_grid(r, supports, radius)?;
    search_grid_with(r, queries, supports, &grid, limit, variant)
}

/// Record a radius search of `queries` among `supports` already binned into `grid` (at the
/// grid's radius), with the kernel of [`Variant::for_search`].
pub fn search_grid(
    r: &mut Recorder<'_>,
    queries: &Points,
    supports: &Points,
    grid: &SupportGrid,
    limit: usize,
) -> Result<Neighbors> {
    let ordered = cell_order(r.gpu(), queries, supports, limit);
    let variant = Variant::for_search(r.gpu(), ordered);
    search_grid_with(r, queries, supports, grid, limit, variant)
}

/// [`search_grid`] with the kernel chosen by the caller.
pub fn search_grid_with(
    r: &mut Recorder<'_>,
    queries: &Points,
    supports: &Points,
    grid: &SupportGrid,
    limit: usize,
    variant: Variant,
) -> Result<Neighbors> {
    if !variant.available(r.gpu()) {
        return Err(Error::Invalid(format!(
            "radius search: the {} kernel needs subgroups of 8 lanes, which {} does not offer",
            variant.name(),
            r.gpu().adapter().name
        )));
    }
    check_clouds(queries, supports, grid)?;
    let kernel = match variant {
        Variant::Subgroup => &QUERY_SUBGROUP,
        Variant::Portable => &QUERY,
    };
    let search = Search {
        kernel,
        limit,
        radius: grid.radius,
        self_query: variant == Variant::Subgroup && same_points(queries, supports),
    };
    dispatch_search(r, queries, supports, grid, &search)
}

/// Record a nearest-only search (upsampling) of `queries` among `supports` already binned into
/// `grid`: per query the nearest support of its cloud with `d < radius` (ties by index) or the
/// shadow, as a matrix of width 1; `count` is 1 for a row with a neighbour, else 0 (the other
/// supports within the radius are not counted, so cells that cannot hold a nearer support are
/// skipped). `radius` may be below the grid's (its 27 cells still hold every candidate).
pub fn nearest_grid(
    r: &mut Recorder<'_>,
    queries: &Points,
    supports: &Points,
    grid: &SupportGrid,
    radius: f32,
) -> Result<Neighbors> {
    if !(radius > 0.0 && radius <= grid.radius) {
        return Err(Error::Invalid(format!(
            "nearest search: radius {radius} must be positive and at most the grid's cell side {}",
            grid.radius
        )));
    }
    check_clouds(queries, supports, grid)?;
    let search = Search {
        kernel: &NEAREST,
        limit: 1,
        radius,
        self_query: false,
    };
    dispatch_search(r, queries, supports, grid, &search)
}

/// [`nearest_grid`] with the supports binned at `radius` first.
pub fn nearest_search(
    r: &mut Recorder<'_>,
    queries: &Points,
    supports: &Points,
    radius: f32,
) -> Result<Neighbors> {
    let grid = support_grid(r, supports, radius)?;
    nearest_grid(r, queries, supports, &grid, radius)
}

/// Queries and supports come in the same clouds, and the grid is the supports'.
fn check_clouds(queries: &Points, supports: &Points, grid: &SupportGrid) -> Result<()> {
    if queries.clouds != supports.clouds || grid.clouds != supports.clouds {
        return Err(Error::Invalid(format!(
            "radius search: {} query clouds but {} support clouds",
            queries.clouds, supports.clouds
        )));
    }
    Ok(())
}

/// One search's kernel and parameters (the rest comes from the points and the grid).
struct Search {
    kernel: &'static Kernel,
    /// Row width (0: count only).
    limit: usize,
    /// Search radius (at most the grid's cell side).
    radius: f32,
    /// A self search of the subgroup kernel: it takes the queries in the supports' cell order
    /// when the matrix is one chunk.
    self_query: bool,
}

/// Record `search` over `grid`: the output tensors, then one dispatch per chunk of rows that
/// fits a storage binding.
fn dispatch_search(
    r: &mut Recorder<'_>,
    queries: &Points,
    supports: &Points,
    grid: &SupportGrid,
    search: &Search,
) -> Result<Neighbors> {
    let gpu = r.gpu();
    let limit = search.limit;
    let (cells, sorted, cloud_runs) = (&grid.cells, &grid.sorted, &grid.cloud_runs);
    let q_cap = queries.cap.max(1);
    let index = gpu.zeros(&[(q_cap * limit).max(1)], DType::U32)?;
    let dist = gpu.zeros(&[(q_cap * limit).max(1)], DType::F32)?;
    let count = gpu.zeros(&[q_cap], DType::U32)?;
    let no_table;
    let (table, table_stride) = match &grid.table {
        Some((t, stride)) => (t, *stride),
        None => {
            no_table = gpu.zeros(&[1], DType::U32)?;
            (&no_table, 0)
        }
    };
    let chunks = row_chunks(gpu, queries.cap, limit)?;
    // The subgroup kernel takes self-search queries in the supports' cell order, so that a
    // subgroup's lanes are neighbouring queries; rows then land anywhere, so one chunk only.
    let self_query = search.self_query && chunks.len() == 1;
    for c in chunks {
        let p = Params {
            q_cap: queries.cap as u32,
            limit: limit as u32,
            radius2: search.radius * search.radius,
            inv_r: 1.0 / grid.radius,
            q_base: c.start as u32,
            q_len: c.len as u32,
            table_stride: table_stride as u32,
            self_query: self_query as u32,
            one: 1.0,
            _pad: [0; 3],
        };
        r.dispatch_counted(
            search.kernel,
            &[],
            &p,
            &[
                queries.count.bind(),
                queries.xyz.bind(),
                queries.cloud.bind(),
                supports.count.bind(),
                cells.grid.bind(),
                cells.start.bind(),
                cells.key.bind(),
                sorted.bind(),
                cloud_runs.bind(),
                rows(&index, c, limit),
                rows(&dist, c, limit),
                count.bind(),
                table.bind(),
            ],
            &queries.count,
            c.start as u32,
            c.len as u32,
        )?;
    }
    Ok(Neighbors {
        width: limit,
        index,
        count,
        grid: cells.grid.clone(),
    })
}

/// Rows per dispatch: the whole matrix, or as many rows as one storage binding holds.
fn row_chunks(gpu: &Gpu, rows: usize, limit: usize) -> Result<Vec<Chunk>> {
    if limit == 0 {
        return Ok(vec![Chunk {
            start: 0,
            len: rows,
        }]);
    }
    Ok(gpu
        .chunks(rows * limit, limit, 4)?
        .into_iter()
        .map(|c| Chunk {
            start: c.start / limit,
            len: c.len / limit,
        })
        .collect())
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct InvertParams {
    n: u32,
    supports: u32,
    _pad: [u32; 2],
}

const INVERT_KEYS: Kernel = Kernel {
    shader: Shader::Neighbors,
    entry: "invert_keys",
    bindings: &[U, R, W, W, W],
    workgroup: 64,
};
const INVERT_STARTS: Kernel = Kernel {
    shader: Shader::Neighbors,
    entry: "invert_starts",
    bindings: &[U, R, W],
    workgroup: 64,
};

/// A neighbour matrix turned inside out: for each support, the flat positions `q * stride + j`
/// that name it, so scatter-style backward passes become deterministic gathers.
#[derive(Clone, Debug)]
pub struct Inverted {
    /// `[rows * stride]` u32 flat positions grouped by support (ascending), ascending within a
    /// support; shadow entries come last and are outside every support's range.
    pub entries: Tensor,
    /// `[n_supports + 1]` u32: support s owns `entries[start[s]..start[s + 1]]`.
    pub start: Tensor,
}

/// Record the inversion of a `[rows * stride]` neighbour matrix whose entries index
/// `n_supports` supports (entries >= `n_supports` are shadows and are left out).
pub fn invert(
    r: &mut Recorder<'_>,
    index: &Tensor,
    rows: usize,
    stride: usize,
    n_supports: usize,
) -> Result<Inverted> {
    let n = rows * stride;
    if index.len() < n {
        return Err(Error::Invalid(format!(
            "invert: a {rows} x {stride} matrix needs {n} entries, the tensor has {}",
            index.len()
        )));
    }
    let gpu = r.gpu();
    let p = InvertParams {
        n: n as u32,
        supports: n_supports as u32,
        _pad: [0; 2],
    };
    let pairs = crate::ops::scan::SortPairs {
        lo: gpu.zeros(&[n.max(1)], DType::U32)?,
        hi: gpu.zeros(&[n.max(1)], DType::U32)?,
        val: gpu.zeros(&[n.max(1)], DType::U32)?,
    };
    r.dispatch(
        &INVERT_KEYS,
        &[],
        &p,
        &[
            index.bind(),
            pairs.lo.bind(),
            pairs.hi.bind(),
            pairs.val.bind(),
        ],
        n as u32,
    )?;
    let count = gpu.upload(&[n as u32], &[1])?;
    // Keys are at most n_supports (shadows clamp to it).
    let key_bits = u32::BITS - (n_supports as u32).leading_zeros();
    let sorted = crate::ops::scan::radix_sort(r, &count, n, pairs, key_bits, 0)?;
    let start = gpu.zeros(&[n_supports + 1], DType::U32)?;
    r.dispatch(
        &INVERT_STARTS,
        &[],
        &p,
        &[sorted.lo.bind(), start.bind()],
        n as u32 + 1,
    )?;
    Ok(Inverted {
        entries: sorted.val,
        start,
    })
}

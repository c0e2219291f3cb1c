//! Recording work: a [`Recorder`] collects dispatches and copies into one command encoder that
//! is submitted once. Grids past the per-dimension workgroup limit are split into 2-D grids, and
//! [`Gpu::chunks`] plans bindings of tensors larger than one storage binding.

use bytemuck::Pod;

use crate::gpu::pipeline::{Access, Kernel};
use crate::gpu::shaders::Shader;
use crate::gpu::tensor::{Bind, DType, Tensor};
use crate::gpu::Gpu;
use crate::{Error, Result};

/// Writes the indirect arguments of [`Recorder::dispatch_counted`].
const COUNTED_GROUPS: Kernel = Kernel {
    shader: Shader::Dispatch,
    entry: "counted_groups",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 1,
};

/// `shaders/dispatch.wgsl`'s parameters.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CountedParams {
    base: u32,
    len: u32,
    per_group: u32,
    _pad0: u32,
}

/// A dispatch's workgroups: given, or read by the device from a tensor of three u32.
enum Grid<'t> {
    Direct([u32; 3]),
    Indirect(&'t Tensor),
}

/// Workgroup counts for `groups` 1-D workgroups under a per-dimension limit `max`: `(x, y)`
/// with `x * y >= groups` and both within the limit. Shaders recover the linear id as
/// `gid.x + gid.y * nwg.x * WG` and guard the tail.
pub fn split_grid(groups: u32, max: u32) -> (u32, u32) {
    if groups <= max {
        (groups.max(1), 1)
    } else {
        let y = groups.div_ceil(max);
        (groups.div_ceil(y), y)
    }
}

/// An element range of a tensor that fits one storage binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Chunk {
    /// First element.
    pub start: usize,
    /// Number of elements.
    pub len: usize,
}

impl Gpu {
    /// Split `n` elements (each `elem_bytes` wide, in whole `row` elements so rows never
    /// straddle two chunks) into ranges that each fit one storage binding and start at an offset
    /// the device can bind.
    pub fn chunks(&self, n: usize, row: usize, elem_bytes: usize) -> Result<Vec<Chunk>> {
        let caps = self.caps();
        let row_bytes = (row.max(1) * elem_bytes) as u64;
        let align = caps.storage_offset_alignment.max(4) as u64;
        // Rows per chunk: as many as fit, rounded down so each chunk start stays aligned.
        let mut rows = caps.max_storage_binding / row_bytes;
        let step = align / gcd(align, row_bytes);
        rows -= rows % step;
        if rows == 0 {
            return Err(Error::TooLarge {
                what: format!("one row of {row} elements"),
                bytes: row_bytes,
                limit: caps.max_storage_binding,
                remedy: "this row width cannot be bound on this device".into(),
            });
        }
        let per = rows as usize * row.max(1);
        let mut out = Vec::new();
        let mut start = 0;
        while start < n {
            let len = per.min(n - start);
            out.push(Chunk { start, len });
            start += len;
        }
        if out.is_empty() {
            out.push(Chunk { start: 0, len: 0 });
        }
        Ok(out)
    }

    fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// A new recorder on this device.
    pub fn recorder(&self, label: &str) -> Recorder<'_> {
        Recorder {
            pass: None,
            gpu: self,
            encoder: self.encoder(label),
            uniforms: Vec::new(),
            uniform_align: u64::from(self.device.limits().min_uniform_buffer_offset_alignment),
            label: label.to_string(),
            dispatches: 0,
        }
    }

    /// Record and submit a single dispatch (convenience for tests and one-off kernels).
    pub fn run<P: Pod>(
        &self,
        kernel: &Kernel,
        constants: &[(&'static str, u32)],
        params: &P,
        binds: &[Bind<'_>],
        invocations: u32,
    ) -> Result<()> {
        let mut r = self.recorder(kernel.entry);
        r.dispatch(kernel, constants, params, binds, invocations)?;
        r.submit()
    }
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// Bytes of one uniform slab: the parameter blocks of up to this many bytes of dispatches share
/// one buffer, written once when the recording is submitted.
const UNIFORM_SLAB: u64 = 1 << 18;

/// Collects dispatches into one command encoder; [`Recorder::submit`] sends them at once.
///
/// Two fixed costs of a dispatch are shared here, both measured on lavapipe
/// (`examples/dispatch_cost`): consecutive dispatches go into ONE compute pass (wgpu still
/// orders each against the ones before it), and their parameter blocks are packed into shared
/// uniform slabs, uploaded at submission, instead of one new buffer per dispatch.
pub struct Recorder<'g> {
    /// The open compute pass, closed before any other command is recorded (declared before
    /// the encoder so that it is dropped first).
    pass: Option<wgpu::ComputePass<'static>>,
    gpu: &'g Gpu,
    encoder: wgpu::CommandEncoder,
    /// Uniform slabs and the bytes packed into each so far.
    uniforms: Vec<(wgpu::Buffer, Vec<u8>)>,
    /// The device's uniform offset alignment, read once rather than per dispatch.
    uniform_align: u64,
    label: String,
    dispatches: usize,
}

impl<'g> Recorder<'g> {
    /// The device.
    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    /// The encoder, for commands outside compute passes (the open pass is closed first).
    pub(crate) fn encoder(&mut self) -> &mut wgpu::CommandEncoder {
        self.pass = None;
        &mut self.encoder
    }

    /// Number of dispatches recorded so far.
    pub fn dispatches(&self) -> usize {
        self.dispatches
    }

    /// Pack `bytes` (padded to 16) into the current uniform slab: the buffer and offset.
    fn uniform(&mut self, bytes: &[u8]) -> (usize, u64, u64) {
        let size = bytes.len().next_multiple_of(16).max(16) as u64;
        let align = self.uniform_align;
        let fits = |used: usize| (used as u64).next_multiple_of(align) + size <= UNIFORM_SLAB;
        if !self
            .uniforms
            .last()
            .is_some_and(|(_, used)| fits(used.len()))
        {
            let buffer = self.gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: UNIFORM_SLAB,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.uniforms.push((buffer, Vec::new()));
        }
        let slab = self.uniforms.len() - 1;
        let used = &mut self.uniforms[slab].1;
        let offset = (used.len() as u64).next_multiple_of(align);
        used.resize(offset as usize, 0);
        used.extend_from_slice(bytes);
        used.resize((offset + size) as usize, 0);
        (slab, offset, size)
    }

    /// Upload the packed uniforms (they reach the device before the next submission's commands).
    fn flush_uniforms(&self) {
        for (buffer, bytes) in &self.uniforms {
            if !bytes.is_empty() {
                self.gpu.queue.write_buffer(buffer, 0, bytes);
            }
        }
    }

    /// Record `kernel` over `invocations` 1-D invocations (split into a 2-D grid if needed).
    /// `params` is the kernel's uniform block (binding 0 when the kernel declares one).
    pub fn dispatch<P: Pod>(
        &mut self,
        kernel: &Kernel,
        constants: &[(&'static str, u32)],
        params: &P,
        binds: &[Bind<'_>],
        invocations: u32,
    ) -> Result<()> {
        let groups = invocations.div_ceil(kernel.workgroup);
        let (x, y) = split_grid(groups, self.gpu.caps().max_workgroups_per_dim);
        self.dispatch_groups(kernel, constants, params, binds, [x, y, 1])
    }

    /// Record `kernel` over rows `[base, base + len)` of a set whose size is on the device
    /// (`count[0]`, u32, e.g. [`crate::ops::voxel::Points::count`]): a first one-invocation
    /// dispatch writes the workgroups that hold rows, and `kernel` runs as an indirect dispatch
    /// of just those (a 1-D grid: `nwg.y` is 1). The kernel still reads the count and guards
    /// its rows, so it works either way: where `len` rows could need a 2-D grid, it is
    /// dispatched over all `len` as [`Recorder::dispatch`] does.
    ///
    /// Why: a set's capacity is known on the host, its size only on the device, and a
    /// dispatch over the capacity runs workgroups with nothing to do. On llvmpipe that also
    /// serialises the work, since each thread takes one contiguous run of the workgroups:
    /// a pyramid level holding 40% of its capacity ran its searches on one core.
    #[allow(clippy::too_many_arguments)]
    pub fn dispatch_counted<P: Pod>(
        &mut self,
        kernel: &Kernel,
        constants: &[(&'static str, u32)],
        params: &P,
        binds: &[Bind<'_>],
        count: &Tensor,
        base: u32,
        len: u32,
    ) -> Result<()> {
        if len.div_ceil(kernel.workgroup) > self.gpu.caps().max_workgroups_per_dim {
            return self.dispatch(kernel, constants, params, binds, len);
        }
        let args = self.gpu.empty(&[3], DType::U32)?;
        let p = CountedParams {
            base,
            len,
            per_group: kernel.workgroup,
            _pad0: 0,
        };
        self.dispatch_groups(
            &COUNTED_GROUPS,
            &[],
            &p,
            &[count.bind(), args.bind()],
            [1, 1, 1],
        )?;
        self.issue(kernel, constants, params, binds, Grid::Indirect(&args))
    }

    /// Record `kernel` over an explicit workgroup grid.
    pub fn dispatch_groups<P: Pod>(
        &mut self,
        kernel: &Kernel,
        constants: &[(&'static str, u32)],
        params: &P,
        binds: &[Bind<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        self.issue(kernel, constants, params, binds, Grid::Direct(groups))
    }

    fn issue<P: Pod>(
        &mut self,
        kernel: &Kernel,
        constants: &[(&'static str, u32)],
        params: &P,
        binds: &[Bind<'_>],
        grid: Grid<'_>,
    ) -> Result<()> {
        let pipeline = self.gpu.pipeline(kernel, constants)?;
        let has_uniform = kernel.bindings.first() == Some(&Access::Uniform);
        let storage = &kernel.bindings[usize::from(has_uniform)..];
        if binds.len() != storage.len() {
            return Err(Error::Invalid(format!(
                "{}: {} buffers bound, kernel declares {}",
                kernel.entry,
                binds.len(),
                storage.len()
            )));
        }
        let limit = self.gpu.caps().max_storage_binding;
        for b in binds {
            if b.size > limit {
                return Err(Error::TooLarge {
                    what: format!("a binding of {}", kernel.entry),
                    bytes: b.size,
                    limit,
                    remedy: "bind it in chunks (Gpu::chunks)".into(),
                });
            }
        }
        let gpu = self.gpu;
        let context = format!("{} in {}", kernel.entry, self.label);
        let uniform = has_uniform.then(|| self.uniform(bytemuck::bytes_of(params)));
        let uniforms = &self.uniforms;
        let group = gpu.scoped(&context, || {
            let mut entries = Vec::with_capacity(kernel.bindings.len());
            if let Some((slab, offset, size)) = uniform {
                entries.push(wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &uniforms[slab].0,
                        offset,
                        size: wgpu::BufferSize::new(size),
                    }),
                });
            }
            for (i, b) in binds.iter().enumerate() {
                entries.push(wgpu::BindGroupEntry {
                    binding: (i + usize::from(has_uniform)) as u32,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: b.buffer,
                        offset: b.offset,
                        size: wgpu::BufferSize::new(b.size),
                    }),
                });
            }
            gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel.entry),
                layout: &pipeline.layout,
                entries: &entries,
            })
        })?;
        let encoder = &mut self.encoder;
        let pass = self.pass.get_or_insert_with(|| {
            encoder
                .begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("aegis"),
                    timestamp_writes: None,
                })
                .forget_lifetime()
        });
        pass.set_pipeline(&pipeline.pipeline);
        pass.set_bind_group(0, &group, &[]);
        match grid {
            Grid::Direct(g) => pass.dispatch_workgroups(g[0], g[1], g[2]),
            Grid::Indirect(args) => pass.dispatch_workgroups_indirect(&args.buffer, 0),
        }
        self.dispatches += 1;
        if let Some(profile) = &gpu.profile {
            // Everything recorded before this dispatch is flushed first, so the time is its own.
            self.pass = None;
            if let Some((slab, offset, size)) = uniform {
                let (buffer, bytes) = &self.uniforms[slab];
                let range = offset as usize..(offset + size) as usize;
                gpu.queue.write_buffer(buffer, offset, &bytes[range]);
            }
            let label = self.label.clone();
            let dispatch = std::mem::replace(&mut self.encoder, gpu.encoder(&label));
            let t = std::time::Instant::now();
            gpu.scoped(&context, || gpu.queue.submit([dispatch.finish()]))?;
            gpu.wait()?;
            let seconds = t.elapsed().as_secs_f64();
            let groups = match grid {
                Grid::Direct(g) => g,
                Grid::Indirect(args) => {
                    let a = gpu.read::<u32>(args)?;
                    [a[0], a[1], a[2]]
                }
            };
            let mut p = profile.lock().expect("profile");
            let e = p.entry(kernel.entry).or_default();
            e.dispatches += 1;
            e.seconds += seconds;
            e.slowest = e.slowest.max(seconds);
            e.workgroups += groups.iter().map(|&g| u64::from(g)).product::<u64>();
        }
        Ok(())
    }

    /// Record a copy of `len` elements from `src[src_start..]` to `dst[dst_start..]`.
    pub fn copy(
        &mut self,
        src: &Tensor,
        src_start: usize,
        dst: &Tensor,
        dst_start: usize,
        len: usize,
    ) -> Result<()> {
        if src_start + len > src.len() || dst_start + len > dst.len() {
            return Err(Error::Invalid(format!(
                "copy of {len} elements out of range ({:?} -> {:?})",
                src.shape(),
                dst.shape()
            )));
        }
        if len > 0 {
            self.encoder().copy_buffer_to_buffer(
                &src.buffer,
                (src_start * 4) as u64,
                &dst.buffer,
                (dst_start * 4) as u64,
                (len * 4) as u64,
            );
        }
        Ok(())
    }

    /// Record zeroing every byte of `t`: a transfer command, not a dispatch (on lavapipe a
    /// memset instead of a compute launch across the thread pool).
    pub fn zero(&mut self, t: &Tensor) {
        if t.bytes() > 0 {
            self.encoder().clear_buffer(&t.buffer, 0, Some(t.bytes()));
        }
    }

    /// Submit everything recorded.
    pub fn submit(mut self) -> Result<()> {
        let gpu = self.gpu;
        self.pass = None;
        self.flush_uniforms();
        let encoder = self.encoder;
        gpu.scoped(&format!("submitting {}", self.label), || {
            gpu.queue.submit([encoder.finish()]);
        })?;
        gpu.check_health()
    }
}

#[cfg(test)]
mod tests {
    use super::split_grid;
    use crate::gpu::pipeline::{Access, Kernel};
    use crate::gpu::shaders::Shader;
    use crate::gpu::DType;

    /// `shaders/elementwise.wgsl`'s fill, which guards only its own `n`: every element of a
    /// workgroup that runs is written, so the written prefix shows the grid's size.
    const FILL: Kernel = Kernel {
        shader: Shader::Elementwise,
        entry: "fill",
        bindings: &[Access::Uniform, Access::ReadWrite],
        workgroup: 256,
    };

    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    struct FillParams {
        n: u32,
        _pad: u32,
        a: f32,
        b: f32,
    }

    #[test]
    fn counted_dispatches_run_the_workgroups_that_hold_rows() {
        let gpu = crate::Gpu::new().unwrap();
        // (rows on the device, first row, rows asked for) -> workgroups of 256 that run.
        for (count, base, len, groups) in [
            (300u32, 0u32, 1000u32, 2usize),
            (1000, 0, 1000, 4),
            (256, 0, 1000, 1),
            (1000, 600, 300, 2),
            (1000, 900, 300, 1),
            (500, 600, 300, 0),
            (0, 0, 1000, 0),
        ] {
            let y = gpu.zeros(&[1024], DType::F32).unwrap();
            let c = gpu.upload(&[count], &[1]).unwrap();
            let p = FillParams {
                n: 1024,
                _pad: 0,
                a: 1.0,
                b: 0.0,
            };
            let mut r = gpu.recorder("counted dispatch test");
            r.dispatch_counted(&FILL, &[], &p, &[y.bind()], &c, base, len)
                .unwrap();
            r.submit().unwrap();
            let got = gpu.read::<f32>(&y).unwrap();
            let filled = got.iter().take_while(|&&v| v == 1.0).count();
            assert_eq!(
                filled,
                groups * 256,
                "count {count}, base {base}, len {len}"
            );
            assert!(got[filled..].iter().all(|&v| v == 0.0));
        }
    }

    #[test]
    fn grid_split_covers_and_respects_limit() {
        for &(g, max) in &[
            (1u32, 65535u32),
            (65535, 65535),
            (65536, 65535),
            (200_000, 65535),
            (7, 3),
        ] {
            let (x, y) = split_grid(g, max);
            assert!(x <= max && y <= max, "{g}: {x}x{y}");
            assert!(x as u64 * y as u64 >= g as u64, "{g}: {x}x{y}");
        }
    }
}

//! What the operand loads of the subgroup matrix product cost on the chosen adapter: the
//! production kernel beside variants of its 32 x 32 tile that differ only in how A and B reach
//! the registers (matmul_loads.wgsl beside this file says what each does), in GFLOP/s, alternated in
//! rounds so that a slow moment of a shared machine hits every variant alike.
//!
//! Run: `cargo run --release --example matmul_loads [M K N]` (default 1024 1024 1024; M and N
//! multiples of 32, K of 8). The production kernel is checked against an f64 dot product at 64
//! elements, and the variants that compute a product (`mm_storage`, `mm_texture`,
//! `mm_storage_bt`, `mm_u64_bt`) element by element against the production kernel's result,
//! each into an output poisoned with NaN first. Written for llvmpipe at 256 bits, where the
//! loads are about half of the product's time (BENCHMARKS.md, "Matrix products"); it needs
//! subgroups of exactly 8 lanes, and picks the adapter aegis picks (`AEGIS_ADAPTER`).

use std::time::{Duration, Instant};

use aegis::gpu::DType;
use aegis::ops::matmul::{self, MatmulSpec, Trans, Variant};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};
use anyhow::{bail, Context};
use wgpu::util::DeviceExt;
use wgpu::BufferUsages as U;

include!("source.rs");

/// How a variant's B is stored.
#[derive(Clone, Copy, PartialEq)]
enum Layout {
    /// [k, n]
    Rows,
    /// [n, k]
    Transposed,
}

/// (name, entry point, B's layout, whether it computes the product, to be checked).
/// `mm_storage_unchecked` is `mm_storage` built without naga's runtime checks.
const VARIANTS: [(&str, &str, Layout, bool); 8] = [
    ("mm_storage", "mm_storage", Layout::Rows, true),
    ("mm_storage_unchecked", "mm_storage", Layout::Rows, true),
    ("mm_l1", "mm_l1", Layout::Rows, false),
    ("mm_uniform", "mm_uniform", Layout::Rows, false),
    ("mm_texture", "mm_texture", Layout::Rows, true),
    ("mm_storage_bt", "mm_storage_bt", Layout::Transposed, true),
    ("mm_u64_bt", "mm_u64_bt", Layout::Transposed, true),
    ("mm_noload", "mm_noload", Layout::Rows, false),
];

/// Best of five submissions after a warm-up (the JIT runs at the first dispatch).
fn best_of(mut once: impl FnMut() -> anyhow::Result<Duration>) -> anyhow::Result<f64> {
    once()?;
    let mut best = Duration::MAX;
    for _ in 0..5 {
        best = best.min(once()?);
    }
    Ok(best.as_secs_f64())
}

/// A device of its own on the adapter aegis opened, for what aegis's device does not offer
/// (textures, 64-bit integers, entry points outside shaders/).
struct Probe {
    device: wgpu::Device,
    queue: wgpu::Queue,
    module: wgpu::ShaderModule,
    /// The same source without naga's runtime checks (index clamps, loop bounds).
    unchecked: wgpu::ShaderModule,
    int64: bool,
}

impl Probe {
    fn open(name: &str) -> anyhow::Result<Probe> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = wgpu::Backends::VULKAN;
        desc.flags = wgpu::InstanceFlags::empty();
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN))
            .into_iter()
            .find(|a| a.get_info().name == name)
            .with_context(|| format!("no Vulkan adapter named {name}"))?;
        let int64 = adapter.features().contains(wgpu::Features::SHADER_INT64);
        let mut features = wgpu::Features::SUBGROUP;
        if int64 {
            features |= wgpu::Features::SHADER_INT64;
        }
        let (device, queue) =
            pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
                label: Some("matmul_loads"),
                required_features: features,
                required_limits: adapter.limits(),
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            }))?;
        let source = matmul_loads_source(int64);
        let desc = || wgpu::ShaderModuleDescriptor {
            label: Some("matmul_loads"),
            source: wgpu::ShaderSource::Wgsl(source.as_str().into()),
        };
        let module = device.create_shader_module(desc());
        // SAFETY: the probe's kernels index inside their bindings for the shapes main() accepts
        // (m, n multiples of 32, k of 8: the tiles cover C exactly; uniform reads are wrapped
        // inside their 4,096 vec4s), and every loop ends after k / 4 or 32 trips.
        let unchecked = unsafe {
            device.create_shader_module_trusted(desc(), wgpu::ShaderRuntimeChecks::unchecked())
        };
        Ok(Probe {
            device,
            queue,
            module,
            unchecked,
            int64,
        })
    }

    fn buffer(&self, data: &[f32], usage: wgpu::BufferUsages) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: bytemuck::cast_slice(data),
                usage,
            })
    }

    /// `data` [h, 4 w] as an rgba32float texture w x h.
    fn texture(&self, data: &[f32], w: usize, h: usize) -> wgpu::TextureView {
        let size = wgpu::Extent3d {
            width: w as u32,
            height: h as u32,
            depth_or_array_layers: 1,
        };
        let t = self.device.create_texture(&wgpu::TextureDescriptor {
            label: None,
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba32Float,
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        self.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &t,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            bytemuck::cast_slice(data),
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some((w * 16) as u32),
                rows_per_image: Some(h as u32),
            },
            size,
        );
        t.create_view(&Default::default())
    }

    fn wait(&self) -> anyhow::Result<()> {
        self.device.poll(wgpu::PollType::wait_indefinitely())?;
        Ok(())
    }

    fn read(&self, buf: &wgpu::Buffer) -> anyhow::Result<Vec<f32>> {
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: buf.size(),
            usage: U::MAP_READ | U::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buf, 0, &staging, 0, buf.size());
        self.queue.submit([enc.finish()]);
        staging.slice(..).map_async(wgpu::MapMode::Read, |_| {});
        self.wait()?;
        let view = staging.slice(..).get_mapped_range()?;
        Ok(bytemuck::cast_slice(&view).to_vec())
    }
}

/// The largest difference between two results, NaN if either has one (a NaN compares false and
/// `f32::max` would drop it).
fn worst_difference(x: &[f32], y: &[f32]) -> f32 {
    x.iter().zip(y).fold(0.0, |worst, (a, b)| {
        let d = (a - b).abs();
        if d.is_nan() || d > worst {
            d
        } else {
            worst
        }
    })
}

fn main() -> anyhow::Result<()> {
    let dims: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse())
        .collect::<Result<_, _>>()
        .context("M K N must be whole numbers")?;
    let [m, k, n] = match dims[..] {
        [] => [1024, 1024, 1024],
        [m, k, n] => [m, k, n],
        _ => bail!("give M K N or nothing"),
    };
    if m % 32 != 0 || n % 32 != 0 || k % 8 != 0 || m * n * k == 0 {
        bail!("M and N must be multiples of 32 and K of 8");
    }
    let tiles = (m / 32) * (n / 32);
    if tiles > 65_535 {
        bail!("{tiles} tiles of 32 x 32 are more workgroups than one dispatch takes (65,535)");
    }
    let gpu = Gpu::new()?;
    let name = gpu.adapter().name.clone();
    if matmul::subgroup_lanes(gpu.caps()) != Some(8) {
        bail!("{name}: the tiles here need subgroups of exactly 8 lanes (llvmpipe at 256 bits)");
    }
    let probe = Probe::open(&name)?;
    println!("adapter: {name} ({})", gpu.adapter().driver_info);

    let mut rng = Rng::new(1);
    let mut random = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.f32() - 0.5).collect() };
    let a = random(m * k);
    // B [k, n] for Layout::Rows; the same values read as B^T [n, k] for Transposed.
    let b = random(k * n);
    let flop = 2.0 * (m * k * n) as f64;
    // A bound on the f32 error of a dot product of k terms in [-0.5, 0.5): 4 sqrt(k) epsilons
    // of the largest possible sum of |a b|, about 30 times the typical error.
    let tolerance = 4.0 * (k as f32).sqrt() * f32::EPSILON * k as f32 * 0.25;

    // The production kernel, through aegis's own device, gives the reference of each layout.
    let ga = gpu.upload(&a, &[m, k])?;
    let gb_rows = gpu.upload(&b, &[k, n])?;
    let gb_t = gpu.upload(&b, &[n, k])?;
    let gc = gpu.empty(&[m, n], DType::F32)?;
    // One submission of the production product of A and `b` into gc.
    let production = |b: &Tensor, tb: Trans| -> anyhow::Result<Duration> {
        let spec = MatmulSpec {
            tb,
            variant: Some(Variant::Subgroup),
            ..MatmulSpec::default()
        };
        let t = Instant::now();
        let mut r = gpu.recorder("matmul_loads");
        matmul::matmul(&mut r, &ga, b, &gc, spec)?;
        r.submit()?;
        gpu.wait()?;
        Ok(t.elapsed())
    };
    production(&gb_rows, Trans::No)?;
    let reference_rows = gpu.read::<f32>(&gc)?;
    production(&gb_t, Trans::Yes)?;
    let reference_t = gpu.read::<f32>(&gc)?;
    let mut pick = Rng::new(2);
    for _ in 0..64 {
        let (i, j) = (pick.below(m), pick.below(n));
        let dot: f64 = (0..k)
            .map(|q| f64::from(a[i * k + q]) * f64::from(b[q * n + j]))
            .sum();
        let dot_t: f64 = (0..k)
            .map(|q| f64::from(a[i * k + q]) * f64::from(b[j * k + q]))
            .sum();
        let err = (dot - f64::from(reference_rows[i * n + j]))
            .abs()
            .max((dot_t - f64::from(reference_t[i * n + j])).abs());
        if err.is_nan() || err > f64::from(tolerance) {
            bail!("the production kernel is wrong at ({i}, {j}): error {err:e}");
        }
    }

    // The probe's operands and one pipeline and bind group per variant, built once.
    let params = probe
        .device
        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: bytemuck::cast_slice(&[m as u32, k as u32, n as u32, 0]),
            usage: U::UNIFORM,
        });
    let a_buf = probe.buffer(&a, U::STORAGE);
    let b_buf = probe.buffer(&b, U::STORAGE);
    let c_buf = probe.buffer(&vec![0.0; m * n], U::STORAGE | U::COPY_SRC | U::COPY_DST);
    let poison = vec![f32::NAN; m * n];
    let a_tex = probe.texture(&a, k / 4, m);
    let b_tex = probe.texture(&b, n / 4, k);
    // mm_uniform's 64 KiB of each (zero past a small operand's end).
    let window = |x: &[f32]| {
        let mut w = x[..x.len().min(16384)].to_vec();
        w.resize(16384, 0.0);
        probe.buffer(&w, U::UNIFORM)
    };
    let a_uniform = window(&a);
    let b_uniform = window(&b);
    let variants: Vec<_> = VARIANTS
        .into_iter()
        .filter(|&(name, ..)| name != "mm_u64_bt" || probe.int64)
        .map(|(name, entry, layout, checked)| {
            let module = if name.ends_with("_unchecked") {
                &probe.unchecked
            } else {
                &probe.module
            };
            let pipeline = probe
                .device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(name),
                    layout: None,
                    module,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    cache: None,
                });
            let operands = match entry {
                "mm_texture" => [
                    (4, wgpu::BindingResource::TextureView(&a_tex)),
                    (5, wgpu::BindingResource::TextureView(&b_tex)),
                ],
                "mm_u64_bt" => [
                    (6, a_buf.as_entire_binding()),
                    (7, b_buf.as_entire_binding()),
                ],
                "mm_uniform" => [
                    (8, a_uniform.as_entire_binding()),
                    (9, b_uniform.as_entire_binding()),
                ],
                _ => [
                    (2, a_buf.as_entire_binding()),
                    (3, b_buf.as_entire_binding()),
                ],
            };
            let mut entries = vec![
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: params.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: c_buf.as_entire_binding(),
                },
            ];
            entries.extend(
                operands
                    .into_iter()
                    .map(|(binding, resource)| wgpu::BindGroupEntry { binding, resource }),
            );
            let group = probe.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &pipeline.get_bind_group_layout(0),
                entries: &entries,
            });
            (name, layout, checked, pipeline, group)
        })
        .collect();
    let run = |pipeline: &wgpu::ComputePipeline, group: &wgpu::BindGroup| {
        let t = Instant::now();
        let mut enc = probe.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, group, &[]);
            pass.dispatch_workgroups(tiles as u32, 1, 1);
        }
        probe.queue.submit([enc.finish()]);
        probe.wait()?;
        Ok(t.elapsed())
    };

    println!("{m} x {k} x {n}, best of 5 submissions each, three rounds");
    for round in 1..=3 {
        println!("round {round}");
        let seconds = best_of(|| production(&gb_rows, Trans::No))?;
        println!(
            "  {:<20} {:>6.1} GFLOP/s",
            "production",
            flop / seconds / 1e9
        );
        for (name, layout, checked, pipeline, group) in &variants {
            probe
                .queue
                .write_buffer(&c_buf, 0, bytemuck::cast_slice(&poison));
            let seconds = best_of(|| run(pipeline, group))?;
            let note = if *checked {
                let reference = match layout {
                    Layout::Rows => &reference_rows,
                    Layout::Transposed => &reference_t,
                };
                let worst = worst_difference(&probe.read(&c_buf)?, reference);
                if worst.is_nan() || worst > tolerance {
                    bail!("{name} is wrong: {worst:e} from the production kernel's product");
                }
                format!("within {worst:.1e} of production")
            } else {
                "not a product".to_string()
            };
            println!(
                "  {name:<20} {:>6.1} GFLOP/s ({note})",
                flop / seconds / 1e9
            );
        }
        if !probe.int64 {
            println!(
                "  {:<20} skipped: no 64-bit integers on this adapter",
                "mm_u64_bt"
            );
        }
    }
    Ok(())
}

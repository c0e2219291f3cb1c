//! What the operand loads of the subgroup matrix product cost on the chosen adapter: the
//! production kernel beside variants of its 32 x 32 tile that differ only in how A and B reach
//! the registers (examples/matmul_loads.wgsl says what each does), in GFLOP/s, alternated in
//! rounds so that a slow moment of a shared machine hits every variant alike.
//!
//! Run: `cargo run --release --example matmul_loads [M K N]` (default 1024 1024 1024; M and N
//! multiples of 32, K of 8). Every variant but `noload` is checked against a CPU dot product at a
//! few elements. Written for llvmpipe, where the loads are most of the product's time
//! (BENCHMARKS.md, "What the loads cost"); it runs on any adapter with subgroups of 8.

use std::time::{Duration, Instant};

use aegis::gpu::DType;
use aegis::ops::matmul::{self, MatmulSpec, Variant};
use aegis::Gpu;
use anyhow::{bail, Context};
use wgpu::util::DeviceExt;

const SHADER: &str = include_str!("matmul_loads.wgsl");
const SHADER_INT64: &str = include_str!("matmul_loads_int64.wgsl");

/// How a variant's B is stored.
#[derive(Clone, Copy, PartialEq)]
enum Layout {
    /// [k, n]
    Rows,
    /// [n, k]
    Transposed,
}

/// (entry point, B's layout, whether its result is a product to check).
const VARIANTS: [(&str, Layout, bool); 7] = [
    ("mm_storage", Layout::Rows, true),
    ("mm_l1", Layout::Rows, false),
    ("mm_uniform", Layout::Rows, false),
    ("mm_texture", Layout::Rows, true),
    ("mm_storage_bt", Layout::Transposed, true),
    ("mm_u64_bt", Layout::Transposed, true),
    ("mm_noload", Layout::Rows, false),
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

struct Probe {
    device: wgpu::Device,
    queue: wgpu::Queue,
    module: wgpu::ShaderModule,
    int64: bool,
}

impl Probe {
    fn open() -> anyhow::Result<Probe> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = wgpu::Backends::VULKAN;
        desc.flags = wgpu::InstanceFlags::empty();
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN))
            .into_iter()
            .find(|a| {
                let want = std::env::var("AEGIS_ADAPTER").unwrap_or_default();
                want.is_empty() || a.get_info().name.contains(&want)
            })
            .context("no Vulkan adapter (or none matching AEGIS_ADAPTER)")?;
        if !adapter.features().contains(wgpu::Features::SUBGROUP) {
            bail!("{} has no subgroups", adapter.get_info().name);
        }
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
        let source = if int64 {
            format!("{SHADER}\n{SHADER_INT64}")
        } else {
            SHADER.to_string()
        };
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("matmul_loads"),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        Ok(Probe {
            device,
            queue,
            module,
            int64,
        })
    }

    fn storage(&self, data: &[f32], usage: wgpu::BufferUsages) -> wgpu::Buffer {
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
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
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
    let probe = Probe::open()?;
    let gpu = Gpu::new()?;
    println!(
        "adapter: {} ({})",
        gpu.adapter().name,
        gpu.adapter().driver_info
    );
    let mut rng = aegis::rng::Rng::new(1);
    let mut random = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.f32() - 0.5).collect() };
    let a = random(m * k);
    let b = random(k * n);
    let flop = 2.0 * (m * k * n) as f64;

    // The probe's operands: `b` is B [k, n] for Layout::Rows and B^T [n, k] for Transposed.
    use wgpu::BufferUsages as U;
    let params = probe
        .device
        .create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: bytemuck::cast_slice(&[m as u32, k as u32, n as u32, 0]),
            usage: U::UNIFORM,
        });
    let a_buf = probe.storage(&a, U::STORAGE);
    let b_buf = probe.storage(&b, U::STORAGE);
    let c_buf = probe.storage(&vec![0.0; m * n], U::STORAGE | U::COPY_SRC);
    // mm_uniform's 64 KiB of each (zero past a small operand's end).
    let window = |x: &[f32]| {
        let mut w = x[..x.len().min(16384)].to_vec();
        w.resize(16384, 0.0);
        probe.storage(&w, U::UNIFORM)
    };
    let a_uniform = window(&a);
    let b_uniform = window(&b);
    let a_tex = probe.texture(&a, k / 4, m);
    let b_tex = probe.texture(&b, n / 4, k);
    let reference = |layout: Layout, i: usize, j: usize| -> f32 {
        (0..k)
            .map(|q| {
                let bq = match layout {
                    Layout::Rows => b[q * n + j],
                    Layout::Transposed => b[j * k + q],
                };
                a[i * k + q] * bq
            })
            .sum()
    };
    let worst_error = |c: &[f32], layout: Layout| -> f32 {
        [(0, 0), (m - 1, n - 1), (m / 3, n / 5), (7, n - 3)]
            .iter()
            .map(|&(i, j)| (reference(layout, i, j) - c[i * n + j]).abs())
            .fold(0.0, f32::max)
    };

    let run = |entry: &str, layout: Layout, checked: bool| -> anyhow::Result<String> {
        let pipeline = probe
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: None,
                module: &probe.module,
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
        let seconds = best_of(|| {
            let t = Instant::now();
            let mut enc = probe.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_pipeline(&pipeline);
                pass.set_bind_group(0, &group, &[]);
                pass.dispatch_workgroups(((m / 32) * (n / 32)) as u32, 1, 1);
            }
            probe.queue.submit([enc.finish()]);
            probe.wait()?;
            Ok(t.elapsed())
        })?;
        let check = if checked {
            let err = worst_error(&probe.read(&c_buf)?, layout);
            if err > 1e-4 * k as f32 {
                bail!("{entry} is wrong: error {err:e}");
            }
            format!("error {err:.1e}")
        } else {
            "not a product".to_string()
        };
        Ok(format!("{:>6.1} GFLOP/s ({check})", flop / seconds / 1e9))
    };

    // The production kernel (ops::matmul, subgroup variant) through aegis's own device.
    let ga = gpu.upload(&a, &[m, k])?;
    let gb = gpu.upload(&b, &[k, n])?;
    let gc = gpu.empty(&[m, n], DType::F32)?;
    let production = || -> anyhow::Result<String> {
        if !Variant::Subgroup.available(&gpu) {
            return Ok("not available here".into());
        }
        let spec = MatmulSpec {
            variant: Some(Variant::Subgroup),
            ..MatmulSpec::default()
        };
        let seconds = best_of(|| {
            let t = Instant::now();
            let mut r = gpu.recorder("matmul_loads");
            matmul::matmul(&mut r, &ga, &gb, &gc, spec)?;
            r.submit()?;
            gpu.wait()?;
            Ok(t.elapsed())
        })?;
        let err = worst_error(&gpu.read::<f32>(&gc)?, Layout::Rows);
        Ok(format!(
            "{:>6.1} GFLOP/s (error {err:.1e})",
            flop / seconds / 1e9
        ))
    };

    println!("{m} x {k} x {n}, best of 5 submissions each, three rounds");
    for round in 1..=3 {
        println!("round {round}");
        println!("  {:<14} {}", "production", production()?);
        for (entry, layout, checked) in VARIANTS {
            if entry == "mm_u64_bt" && !probe.int64 {
                println!("  {entry:<14} skipped: no 64-bit integers on this adapter");
                continue;
            }
            println!("  {entry:<14} {}", run(entry, layout, checked)?);
        }
    }
    Ok(())
}

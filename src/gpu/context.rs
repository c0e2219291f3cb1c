//! Adapter choice and device creation: the [`Gpu`] every op runs on.

use std::sync::{Arc, Mutex};

use crate::gpu::pipeline::PipelineCache;
use crate::{Error, Result};

/// Environment variable that picks an adapter by name (like `--adapter`).
pub const ADAPTER_ENV: &str = "AEGIS_ADAPTER";

/// Environment variable that, when set to anything but `0`, opens devices without the optional
/// features (subgroups, f32 atomics, f16, timestamps) so the fallback kernels run.
pub const NO_OPTIONAL_ENV: &str = "AEGIS_NO_OPTIONAL_FEATURES";
/// Set (non-empty, not `0`) to time every kernel: each dispatch is then submitted alone and
/// waited for, so runs get slower; the table goes to stderr when the [`Gpu`] is dropped.
pub const PROFILE_ENV: &str = "AEGIS_PROFILE";
/// Set to `gpu` to run the kernels a GPU gets on any adapter, a CPU one included (`auto` or
/// unset: each adapter's own); [`GpuOptions::gpu_kernels`].
pub const KERNELS_ENV: &str = "AEGIS_KERNELS";

/// What aegis needs to know about an adapter, independent of wgpu's types.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterDesc {
    /// Adapter name, e.g. "llvmpipe (LLVM 19.1.7, 256 bits)".
    pub name: String,
    /// Graphics API backend ("vulkan").
    pub backend: String,
    /// "discrete", "integrated", "virtual", "cpu" or "other".
    pub device_type: String,
    /// Driver name, e.g. "llvmpipe".
    pub driver: String,
    /// Driver version string, e.g. "Mesa 25.0.7-2~bpo12+1 (LLVM 19.1.7)".
    pub driver_info: String,
    /// The limits and features that matter to aegis.
    pub caps: Caps,
}

/// What the profile keeps per kernel entry point.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Profiled {
    pub dispatches: u64,
    pub seconds: f64,
    /// Workgroups over all its dispatches.
    pub workgroups: u64,
    /// Its slowest single dispatch: on llvmpipe the first one of each variant, which includes
    /// the JIT compile of the shader (unless Mesa's shader cache already held it).
    pub slowest: f64,
}

/// Limits and optional features of an adapter (or of an opened device).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Caps {
    /// Largest storage-buffer binding, bytes.
    pub max_storage_binding: u64,
    /// Largest buffer, bytes.
    pub max_buffer: u64,
    /// Alignment of storage-buffer binding offsets, bytes.
    pub storage_offset_alignment: u32,
    /// Workgroups per dispatch dimension.
    pub max_workgroups_per_dim: u32,
    /// Invocations per workgroup.
    pub max_invocations_per_workgroup: u32,
    /// Workgroup memory, bytes.
    pub max_workgroup_storage: u32,
    /// Storage buffers one shader may bind.
    pub max_storage_buffers_per_stage: u32,
    /// Subgroup operations (`subgroupBroadcast`, `subgroupAdd`, ...).
    pub subgroups: bool,
    /// Smallest and largest subgroup size the adapter reports.
    pub subgroup_size: (u32, u32),
    /// Float atomics on storage buffers.
    pub f32_atomics: bool,
    /// Half-precision arithmetic in shaders.
    pub f16: bool,
    /// Timestamp queries (device-side timing).
    pub timestamps: bool,
}

impl Caps {
    fn read(adapter: &wgpu::Adapter) -> Caps {
        let l = adapter.limits();
        let f = adapter.features();
        let info = adapter.get_info();
        Caps {
            max_storage_binding: l.max_storage_buffer_binding_size,
            max_buffer: l.max_buffer_size,
            storage_offset_alignment: l.min_storage_buffer_offset_alignment,
            max_workgroups_per_dim: l.max_compute_workgroups_per_dimension,
            max_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
            max_workgroup_storage: l.max_compute_workgroup_storage_size,
            max_storage_buffers_per_stage: l.max_storage_buffers_per_shader_stage,
            subgroups: f.contains(wgpu::Features::SUBGROUP),
            subgroup_size: (info.subgroup_min_size, info.subgroup_max_size),
            f32_atomics: f.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC),
            f16: f.contains(wgpu::Features::SHADER_F16),
            timestamps: f.contains(wgpu::Features::TIMESTAMP_QUERY),
        }
    }
}

fn device_type_name(t: wgpu::DeviceType) -> &'static str {
    match t {
        wgpu::DeviceType::DiscreteGpu => "discrete",
        wgpu::DeviceType::IntegratedGpu => "integrated",
        wgpu::DeviceType::VirtualGpu => "virtual",
        wgpu::DeviceType::Cpu => "cpu",
        wgpu::DeviceType::Other => "other",
    }
}

/// Default preference: discrete > integrated > virtual > CPU > other.
fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

fn describe(adapter: &wgpu::Adapter) -> AdapterDesc {
    let info = adapter.get_info();
    AdapterDesc {
        name: info.name.clone(),
        backend: info.backend.to_str().to_string(),
        device_type: device_type_name(info.device_type).to_string(),
        driver: info.driver.clone(),
        driver_info: info.driver_info.clone(),
        caps: Caps::read(adapter),
    }
}

fn instance() -> wgpu::Instance {
    // Vulkan only: it is what every target (GPU or lavapipe) speaks, and the only backend built.
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::VULKAN;
    desc.flags = wgpu::InstanceFlags::empty();
    wgpu::Instance::new(desc)
}

fn adapters(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    let mut list = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
    list.sort_by_key(|a| rank(a.get_info().device_type));
    list
}

/// Every adapter on this machine, best first.
pub fn list_adapters() -> Vec<AdapterDesc> {
    adapters(&instance()).iter().map(describe).collect()
}

/// Pick an adapter: `requested` (case-insensitive substring of the name), else `AEGIS_ADAPTER`,
/// else the best by device type.
fn choose(list: Vec<wgpu::Adapter>, requested: Option<&str>) -> Result<wgpu::Adapter> {
    if list.is_empty() {
        return Err(Error::NoAdapter);
    }
    let env = std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty());
    let Some(want) = requested.map(str::to_string).or(env) else {
        return Ok(list.into_iter().next().expect("non-empty"));
    };
    let needle = want.to_lowercase();
    let names: Vec<String> = list.iter().map(|a| a.get_info().name).collect();
    match list
        .into_iter()
        .find(|a| a.get_info().name.to_lowercase().contains(&needle))
    {
        Some(a) => Ok(a),
        None => Err(Error::AdapterNotFound {
            requested: want,
            available: names,
        }),
    }
}

/// Whether `AEGIS_KERNELS` asks for a GPU's kernels.
fn kernels_from_env() -> Result<bool> {
    match std::env::var(KERNELS_ENV).ok().as_deref() {
        None | Some("") | Some("auto") => Ok(false),
        Some("gpu") => Ok(true),
        Some(other) => Err(Error::Invalid(format!(
            "{KERNELS_ENV}={other:?}: use \"gpu\" (a GPU's kernels on any adapter) or \"auto\" (the adapter's own)"
        ))),
    }
}

/// The optional features aegis uses when the adapter has them.
fn wanted_features(adapter: &wgpu::Adapter) -> wgpu::Features {
    let optional = wgpu::Features::SUBGROUP
        | wgpu::Features::SHADER_FLOAT32_ATOMIC
        | wgpu::Features::SHADER_F16
        | wgpu::Features::TIMESTAMP_QUERY;
    adapter.features() & optional
}

/// Storage buffers that the widest kernels bind (the radius search and `voxel_reduce`: 13),
/// past WebGPU's default of 8, so an adapter must offer at least this many.
pub(crate) const STORAGE_BUFFERS_NEEDED: u32 = 13;

/// The limits the kernels need: the defaults, with storage bindings and buffers raised to what
/// the adapter allows.
fn wanted_limits(adapter: &wgpu::Adapter) -> wgpu::Limits {
    let have = adapter.limits();
    wgpu::Limits {
        max_storage_buffer_binding_size: have.max_storage_buffer_binding_size,
        max_buffer_size: have.max_buffer_size,
        max_storage_buffers_per_shader_stage: have.max_storage_buffers_per_shader_stage.min(16),
        max_compute_workgroup_storage_size: have.max_compute_workgroup_storage_size,
        max_compute_invocations_per_workgroup: have.max_compute_invocations_per_workgroup,
        max_compute_workgroup_size_x: have.max_compute_workgroup_size_x,
        max_compute_workgroup_size_y: have.max_compute_workgroup_size_y,
        max_compute_workgroups_per_dimension: have.max_compute_workgroups_per_dimension,
        min_storage_buffer_offset_alignment: have.min_storage_buffer_offset_alignment,
        min_uniform_buffer_offset_alignment: have.min_uniform_buffer_offset_alignment,
        ..Default::default()
    }
}

/// Options for opening a [`Gpu`].
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Adapter name (case-insensitive substring); `None` = `AEGIS_ADAPTER` or the best one.
    pub adapter: Option<String>,
    /// Open the device without the optional features (to test the fallback paths).
    pub no_optional_features: bool,
    /// Time every kernel ([`Gpu::profile`]); also on when `AEGIS_PROFILE` is set.
    pub profile: bool,
    /// Treat storage bindings as limited to this many bytes when below the adapter's limit:
    /// every op then splits its work as it would on a device with that limit (a bound on the
    /// memory one dispatch touches, and how the tests reach the split paths with small data).
    pub max_storage_binding: Option<u64>,
    /// Pick the kernel variants of a GPU even on a CPU adapter (also on when `AEGIS_KERNELS`
    /// is `gpu`): workgroup-memory matrix tiles, blocked attention, the portable radius
    /// search and a GPU's scratch budget, so that the paths a GPU runs are tested on lavapipe.
    pub gpu_kernels: bool,
}

/// An opened device with its queue, capabilities and pipeline cache. Cheap to share by
/// reference; every op takes `&Gpu`.
pub struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    pub(crate) pipelines: PipelineCache,
    desc: AdapterDesc,
    caps: Caps,
    /// Kernels pick their CPU-adapter variants ([`Gpu::is_cpu`]).
    cpu_kernels: bool,
    lost: Arc<Mutex<Option<String>>>,
    uncaptured: Arc<Mutex<Vec<String>>>,
    /// Per-kernel wall time when profiling (`AEGIS_PROFILE`): entry -> (dispatches, seconds).
    pub(crate) profile: Option<Mutex<std::collections::BTreeMap<&'static str, Profiled>>>,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gpu")
            .field("adapter", &self.desc.name)
            .finish()
    }
}

impl Drop for Gpu {
    /// With `AEGIS_PROFILE` set, the kernel profile goes to stderr when the device closes.
    fn drop(&mut self) {
        if let Some(table) = self.profile_table() {
            eprintln!("{PROFILE_ENV}: kernels on {}\n{table}", self.desc.name);
        }
    }
}

impl Gpu {
    /// Open the default adapter (or `AEGIS_ADAPTER`).
    pub fn new() -> Result<Gpu> {
        Gpu::with_options(&GpuOptions::default())
    }

    /// Open the adapter `opts` asks for.
    pub fn with_options(opts: &GpuOptions) -> Result<Gpu> {
        let instance = instance();
        let adapter = choose(adapters(&instance), opts.adapter.as_deref())?;
        let desc = describe(&adapter);
        let no_optional = opts.no_optional_features
            || std::env::var(NO_OPTIONAL_ENV).is_ok_and(|v| !v.is_empty() && v != "0");
        let features = if no_optional {
            wgpu::Features::empty()
        } else {
            wanted_features(&adapter)
        };
        let limits = wanted_limits(&adapter);
        if limits.max_storage_buffers_per_shader_stage < STORAGE_BUFFERS_NEEDED {
            return Err(Error::DeviceRequest {
                adapter: desc.name.clone(),
                message: format!(
                    "it allows {} storage buffers per shader stage and aegis's radius search \
                     and grid subsampling bind {STORAGE_BUFFERS_NEEDED}; choose another adapter \
                     (aegis devices lists them)",
                    limits.max_storage_buffers_per_shader_stage
                ),
            });
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("aegis"),
            required_features: features,
            required_limits: limits,
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::DeviceRequest {
            adapter: desc.name.clone(),
            message: e.to_string(),
        })?;

        let lost = Arc::new(Mutex::new(None));
        let lost_cb = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            *lost_cb.lock().expect("lost flag") = Some(format!("{reason:?}: {message}"));
        });
        // Errors outside an error scope must not abort the process (wgpu's default handler
        // panics); keep them and report them at the next readback.
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().expect("error sink").push(e.to_string());
        }));

        let mut caps = desc.caps.clone();
        caps.subgroups &= features.contains(wgpu::Features::SUBGROUP);
        caps.f32_atomics &= features.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC);
        caps.f16 &= features.contains(wgpu::Features::SHADER_F16);
        caps.timestamps &= features.contains(wgpu::Features::TIMESTAMP_QUERY);
        if let Some(cap) = opts.max_storage_binding {
            caps.max_storage_binding = caps.max_storage_binding.min(cap.max(4));
        }
        let gpu_kernels = opts.gpu_kernels || kernels_from_env()?;
        Ok(Gpu {
            device,
            queue,
            pipelines: PipelineCache::default(),
            cpu_kernels: desc.device_type == "cpu" && !gpu_kernels,
            desc,
            caps,
            lost,
            uncaptured,
            profile: (opts.profile
                || std::env::var(PROFILE_ENV).is_ok_and(|v| !v.is_empty() && v != "0"))
            .then(Default::default),
        })
    }

    /// The workgroups per dispatch of `entry` so far, on average (`None` unless profiled).
    pub fn profile_workgroups(&self, entry: &str) -> Option<f64> {
        let p = self.profile.as_ref()?.lock().expect("profile");
        p.get(entry)
            .map(|e| e.workgroups as f64 / e.dispatches.max(1) as f64)
    }

    /// The slowest single dispatch of `entry` so far, seconds (`None` unless profiled): on
    /// llvmpipe the first of each variant, with its JIT compile.
    pub fn profile_slowest(&self, entry: &str) -> Option<f64> {
        let p = self.profile.as_ref()?.lock().expect("profile");
        p.get(entry).map(|e| e.slowest)
    }

    /// Whether dispatches are being profiled (`AEGIS_PROFILE=1`).
    pub fn profiling(&self) -> bool {
        self.profile.is_some()
    }

    /// The kernel profile so far, slowest first: `(entry, dispatches, seconds)`. Empty unless
    /// profiling. Each dispatch was submitted alone and waited for, so the times include one
    /// submission each and nothing overlaps.
    pub fn profile(&self) -> Vec<(&'static str, u64, f64)> {
        let Some(p) = &self.profile else {
            return Vec::new();
        };
        let mut v: Vec<_> = p
            .lock()
            .expect("profile")
            .iter()
            .map(|(k, e)| (*k, e.dispatches, e.seconds))
            .collect();
        v.sort_by(|a, b| b.2.total_cmp(&a.2));
        v
    }

    /// Forget the profile so far.
    pub fn profile_reset(&self) {
        if let Some(p) = &self.profile {
            p.lock().expect("profile").clear();
        }
    }

    /// The profile as a table (kernel, dispatches, seconds, share, workgroups per dispatch), or
    /// `None` unless profiling. On a CPU adapter a dispatch of one workgroup runs on one thread,
    /// so the last column shows which kernels leave cores idle.
    pub fn profile_table(&self) -> Option<String> {
        self.profile.as_ref()?;
        let rows = self.profile();
        let total: f64 = rows.iter().map(|r| r.2).sum();
        let mut out = format!(
            "{:<28} {:>10} {:>10} {:>6} {:>12} {:>8}\n",
            "kernel", "dispatches", "seconds", "share", "workgroups", "slowest"
        );
        for (k, n, s) in rows {
            let wg = self.profile_workgroups(k).unwrap_or(0.0);
            let worst = self.profile_slowest(k).unwrap_or(0.0);
            out += &format!(
                "{k:<28} {n:>10} {s:>10.3} {:>5.1}% {wg:>12.1} {worst:>8.3}\n",
                100.0 * s / total.max(1e-12)
            );
        }
        out += &format!("{:<28} {:>10} {total:>10.3}\n", "total", "");
        Some(out)
    }

    /// The adapter this device runs on.
    pub fn adapter(&self) -> &AdapterDesc {
        &self.desc
    }

    /// What the opened device may use (optional features only where requested and present).
    pub fn caps(&self) -> &Caps {
        &self.caps
    }

    /// True on a CPU adapter (lavapipe/llvmpipe), where kernels pick their CPU-friendly
    /// variant; false on a GPU, and on any adapter opened with [`GpuOptions::gpu_kernels`].
    pub fn is_cpu(&self) -> bool {
        self.cpu_kernels
    }

    /// Run `f` inside validation and out-of-memory error scopes; a captured error becomes `Err`.
    pub fn scoped<T>(&self, context: &str, f: impl FnOnce() -> T) -> Result<T> {
        // A lost device accepts no more work: say so instead of whatever wgpu reports.
        if let Some(m) = self.lost.lock().expect("lost flag").clone() {
            return Err(Error::DeviceLost { message: m });
        }
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = pollster::block_on(validation.pop());
        let m = pollster::block_on(oom.pop());
        if let Some(e) = m {
            let _ = e;
            return Err(Error::OutOfMemory {
                context: context.to_string(),
            });
        }
        if let Some(e) = v {
            return Err(Error::Gpu {
                context: context.to_string(),
                message: e.to_string(),
            });
        }
        Ok(out)
    }

    /// Release the device now, before this value is dropped: its memory is freed, and every
    /// later call on it returns [`Error::DeviceLost`] (as after a driver reset).
    pub fn destroy(&self) {
        self.device.destroy();
        // wgpu reports the loss through the callback; record it here too, in case the callback
        // runs only at the next poll.
        let mut lost = self.lost.lock().expect("lost flag");
        lost.get_or_insert_with(|| "Destroyed: the device was released".into());
    }

    /// Err if the device was lost or an error escaped every scope.
    pub(crate) fn check_health(&self) -> Result<()> {
        if let Some(m) = self.lost.lock().expect("lost flag").clone() {
            return Err(Error::DeviceLost { message: m });
        }
        let mut errs = self.uncaptured.lock().expect("error sink");
        if !errs.is_empty() {
            let message = errs.join("; ");
            errs.clear();
            return Err(Error::Gpu {
                context: "an earlier GPU command".into(),
                message,
            });
        }
        Ok(())
    }

    /// Wait for all submitted work (the one place that blocks on the device besides readback).
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::DeviceLost {
                message: e.to_string(),
            })?;
        self.check_health()
    }
}

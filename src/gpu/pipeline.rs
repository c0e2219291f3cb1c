//! Compute pipelines, built once per device and cached by a typed key, with explicit bind
//! group layouts derived from each kernel's binding list.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::gpu::shaders::Shader;
use crate::gpu::Gpu;
use crate::Result;

/// How a kernel uses one binding (all in group 0, numbered in order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    /// `var<uniform>`: the small parameter block.
    Uniform,
    /// `var<storage, read>`.
    Read,
    /// `var<storage, read_write>`.
    ReadWrite,
}

/// Binding lists of the common kernel shape: the uniform block, two writable slots (a kernel
/// that writes one buffer binds it twice) and `n` read-only inputs: `W2R[n]`.
pub const W2R: [&[Access]; 6] = {
    use Access::{Read as R, ReadWrite as W, Uniform as U};
    [
        &[U, W, W],
        &[U, W, W, R],
        &[U, W, W, R, R],
        &[U, W, W, R, R, R],
        &[U, W, W, R, R, R, R],
        &[U, W, W, R, R, R, R, R],
    ]
};

/// A kernel: one entry point of one shader, its bindings and its workgroup size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Kernel {
    /// Source file.
    pub shader: Shader,
    /// Entry point name.
    pub entry: &'static str,
    /// Bindings 0.. of group 0.
    pub bindings: &'static [Access],
    /// Invocations per workgroup along x (the shader's `@workgroup_size`).
    pub workgroup: u32,
}

/// Override constants of a pipeline (name, value); part of the cache key.
pub type Constants = Vec<(&'static str, u32)>;

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct Key {
    kernel: Kernel,
    constants: Constants,
}

/// A built pipeline with the layout its bind groups must use.
pub struct Pipeline {
    pub(crate) pipeline: wgpu::ComputePipeline,
    pub(crate) layout: Arc<wgpu::BindGroupLayout>,
}

/// Per-device cache of shader modules, bind group layouts and pipelines.
#[derive(Default)]
pub struct PipelineCache {
    modules: Mutex<HashMap<Shader, Arc<wgpu::ShaderModule>>>,
    layouts: Mutex<HashMap<&'static [Access], Arc<wgpu::BindGroupLayout>>>,
    pipelines: Mutex<HashMap<Key, Arc<Pipeline>>>,
}

impl PipelineCache {
    fn len(&self) -> usize {
        self.pipelines.lock().expect("pipeline cache").len()
    }
}

fn layout_entries(bindings: &[Access]) -> Vec<wgpu::BindGroupLayoutEntry> {
    bindings
        .iter()
        .enumerate()
        .map(|(i, a)| wgpu::BindGroupLayoutEntry {
            binding: i as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: match a {
                    Access::Uniform => wgpu::BufferBindingType::Uniform,
                    Access::Read => wgpu::BufferBindingType::Storage { read_only: true },
                    Access::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        })
        .collect()
}

impl Gpu {
    fn module(&self, shader: Shader) -> Result<Arc<wgpu::ShaderModule>> {
        let mut modules = self.pipelines.modules.lock().expect("module cache");
        if let Some(m) = modules.get(&shader) {
            return Ok(m.clone());
        }
        let m = self.scoped(&format!("compiling shaders/{}", shader.file()), || {
            self.device
                .create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(shader.file()),
                    source: wgpu::ShaderSource::Wgsl(shader.source().into()),
                })
        })?;
        let m = Arc::new(m);
        modules.insert(shader, m.clone());
        Ok(m)
    }

    fn bind_layout(&self, bindings: &'static [Access]) -> Arc<wgpu::BindGroupLayout> {
        let mut layouts = self.pipelines.layouts.lock().expect("layout cache");
        layouts
            .entry(bindings)
            .or_insert_with(|| {
                Arc::new(
                    self.device
                        .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                            label: Some("aegis bindings"),
                            entries: &layout_entries(bindings),
                        }),
                )
            })
            .clone()
    }

    /// The pipeline for `kernel` with `constants`, built on first use.
    pub fn pipeline(
        &self,
        kernel: &Kernel,
        constants: &[(&'static str, u32)],
    ) -> Result<Arc<Pipeline>> {
        let key = Key {
            kernel: *kernel,
            constants: constants.to_vec(),
        };
        if let Some(p) = self
            .pipelines
            .pipelines
            .lock()
            .expect("pipeline cache")
            .get(&key)
        {
            return Ok(p.clone());
        }
        let storage = kernel
            .bindings
            .iter()
            .filter(|a| **a != Access::Uniform)
            .count() as u32;
        if storage > crate::gpu::context::STORAGE_BUFFERS_NEEDED {
            // The device asks for, and the adapter check insists on, that many: keep them true.
            return Err(crate::Error::Invalid(format!(
                "{}::{} binds {storage} storage buffers, more than the {} a device is opened for",
                kernel.shader.file(),
                kernel.entry,
                crate::gpu::context::STORAGE_BUFFERS_NEEDED
            )));
        }
        let module = self.module(kernel.shader)?;
        let layout = self.bind_layout(kernel.bindings);
        let context = format!("building {}::{}", kernel.shader.file(), kernel.entry);
        let pipeline = self.scoped(&context, || {
            let pl = self
                .device
                .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                    label: Some(kernel.entry),
                    bind_group_layouts: &[Some(&layout)],
                    immediate_size: 0,
                });
            let consts: Vec<(&str, f64)> = constants.iter().map(|&(n, v)| (n, v as f64)).collect();
            self.device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(kernel.entry),
                    layout: Some(&pl),
                    module: &module,
                    entry_point: Some(kernel.entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &consts,
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                })
        })?;
        let p = Arc::new(Pipeline { pipeline, layout });
        self.pipelines
            .pipelines
            .lock()
            .expect("pipeline cache")
            .insert(key, p.clone());
        Ok(p)
    }

    /// Number of pipelines built on this device.
    pub fn pipeline_count(&self) -> usize {
        self.pipelines.len()
    }
}

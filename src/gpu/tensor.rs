//! GPU tensors: a storage buffer with a shape and an element type, upload, and the one
//! readback helper.

use std::sync::Arc;

use bytemuck::Pod;
use wgpu::util::DeviceExt;

use crate::gpu::Gpu;
use crate::{Error, Result};

/// Element type of a [`Tensor`]. All are 4 bytes wide.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// 32-bit unsigned integer (indices, counts, keys).
    U32,
    /// 32-bit signed integer (labels).
    I32,
}

impl DType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        4
    }
}

/// Host element types that map to a [`DType`].
pub trait Element: Pod {
    /// The matching device type.
    const DTYPE: DType;
}
impl Element for f32 {
    const DTYPE: DType = DType::F32;
}
impl Element for u32 {
    const DTYPE: DType = DType::U32;
}
impl Element for i32 {
    const DTYPE: DType = DType::I32;
}

/// A device buffer holding `shape.iter().product()` elements of `dtype`, row-major.
#[derive(Clone, Debug)]
pub struct Tensor {
    pub(crate) buffer: Arc<wgpu::Buffer>,
    shape: Vec<usize>,
    dtype: DType,
}

impl Tensor {
    /// Wrap an existing u32 buffer (crate-internal: timers, staging).
    pub(crate) fn from_raw(buffer: wgpu::Buffer, shape: &[usize]) -> Tensor {
        Tensor {
            buffer: std::sync::Arc::new(buffer),
            shape: shape.to_vec(),
            dtype: DType::U32,
        }
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True when the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Size in bytes of the data (the buffer itself is at least 4 bytes).
    pub fn bytes(&self) -> u64 {
        (self.len() * self.dtype.size()) as u64
    }

    /// The same buffer seen with another shape of equal size.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if n != self.len() {
            return Err(Error::Invalid(format!(
                "cannot reshape {:?} to {:?}",
                self.shape, shape
            )));
        }
        Ok(Tensor {
            buffer: self.buffer.clone(),
            shape: shape.to_vec(),
            dtype: self.dtype,
        })
    }

    /// A binding of the whole tensor.
    pub fn bind(&self) -> Bind<'_> {
        Bind {
            buffer: &self.buffer,
            offset: 0,
            size: self.bytes().max(4),
        }
    }

    /// A binding of elements `[start, start + len)`; `start * 4` must be a multiple of the
    /// device's storage offset alignment (see [`Gpu::chunks`]).
    pub fn bind_range(&self, start: usize, len: usize) -> Bind<'_> {
        Bind {
            buffer: &self.buffer,
            offset: (start * self.dtype.size()) as u64,
            size: ((len * self.dtype.size()) as u64).max(4),
        }
    }
}

/// A buffer range bound to one binding slot.
#[derive(Clone, Copy, Debug)]
pub struct Bind<'a> {
    pub(crate) buffer: &'a wgpu::Buffer,
    pub(crate) offset: u64,
    pub(crate) size: u64,
}

/// Every tensor can also hold indirect dispatch arguments ([`crate::gpu::Recorder::dispatch_counted`]).
const STORAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST)
    .union(wgpu::BufferUsages::INDIRECT);

impl Gpu {
    fn check_size(&self, what: &str, bytes: u64) -> Result<()> {
        let limit = self.caps().max_buffer;
        if bytes > limit {
            return Err(Error::TooLarge {
                what: what.to_string(),
                bytes,
                limit,
                remedy:
                    "use fewer points per cloud, or a smaller batch where the command takes --batch"
                        .into(),
            });
        }
        Ok(())
    }

    /// A tensor with unspecified contents.
    pub fn empty(&self, shape: &[usize], dtype: DType) -> Result<Tensor> {
        let bytes = (shape.iter().product::<usize>() * dtype.size()) as u64;
        self.check_size("a tensor", bytes)?;
        let buffer = self.scoped("allocating a tensor", || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: bytes.max(4).next_multiple_of(4),
                usage: STORAGE,
                mapped_at_creation: false,
            })
        })?;
        Ok(Tensor {
            buffer: Arc::new(buffer),
            shape: shape.to_vec(),
            dtype,
        })
    }

    /// A zero-filled tensor.
    pub fn zeros(&self, shape: &[usize], dtype: DType) -> Result<Tensor> {
        // wgpu zero-initialises new buffers.
        self.empty(shape, dtype)
    }

    /// Upload `data` as a tensor of `shape`.
    pub fn upload<T: Element>(&self, data: &[T], shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::Invalid(format!(
                "upload: {} elements do not fill shape {:?}",
                data.len(),
                shape
            )));
        }
        self.check_size("an upload", std::mem::size_of_val(data) as u64)?;
        let buffer = if data.is_empty() {
            self.empty(shape, T::DTYPE)?.buffer
        } else {
            Arc::new(self.scoped("uploading a tensor", || {
                self.device
                    .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                        label: None,
                        contents: bytemuck::cast_slice(data),
                        usage: STORAGE,
                    })
            })?)
        };
        Ok(Tensor {
            buffer,
            shape: shape.to_vec(),
            dtype: T::DTYPE,
        })
    }

    /// Overwrite the start of `t` with `data` (queued; ordered before later submissions).
    pub fn write<T: Element>(&self, t: &Tensor, data: &[T]) -> Result<()> {
        if std::mem::size_of_val(data) as u64 > t.bytes() {
            return Err(Error::Invalid(format!(
                "write: {} elements do not fit a tensor of {:?}",
                data.len(),
                t.shape
            )));
        }
        if !data.is_empty() {
            self.queue
                .write_buffer(&t.buffer, 0, bytemuck::cast_slice(data));
        }
        Ok(())
    }

    /// Download a whole tensor. This is the one readback helper: it waits for all submitted work.
    pub fn read<T: Element>(&self, t: &Tensor) -> Result<Vec<T>> {
        self.read_prefix(t, t.len())
    }

    /// Download the first `len` elements of a tensor (of a buffer sized for a capacity, the
    /// part in use), waiting for all submitted work.
    pub fn read_prefix<T: Element>(&self, t: &Tensor, len: usize) -> Result<Vec<T>> {
        if T::DTYPE != t.dtype {
            return Err(Error::Invalid(format!(
                "read: tensor is {:?}, asked for {:?}",
                t.dtype,
                T::DTYPE
            )));
        }
        if len > t.len() {
            return Err(Error::Invalid(format!(
                "read: {len} elements asked of a tensor of {:?}",
                t.shape
            )));
        }
        let bytes = (len * t.dtype.size()) as u64;
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let staging = self.scoped("allocating a readback buffer", || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: bytes,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })?;
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("readback"),
            });
        enc.copy_buffer_to_buffer(&t.buffer, 0, &staging, 0, bytes);
        self.scoped("submitting a readback", || {
            self.queue.submit([enc.finish()]);
        })?;
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|_| Error::DeviceLost {
                message: "readback never completed".into(),
            })?
            .map_err(|e| Error::Gpu {
                context: "mapping a readback buffer".into(),
                message: e.to_string(),
            })?;
        let view = slice.get_mapped_range().map_err(|e| Error::Gpu {
            context: "reading a readback buffer".into(),
            message: e.to_string(),
        })?;
        let out = bytemuck::cast_slice::<u8, T>(&view).to_vec();
        drop(view);
        staging.unmap();
        Ok(out)
    }
}

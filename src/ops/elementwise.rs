//! Element-wise launchers: fill (poisoning, zeroing), affine `y = a*y + b`, `z += a*x`.
//! Tensors larger than one storage binding are processed in chunks.

use crate::gpu::{Access, Kernel, Recorder, Shader, Tensor};
use crate::{Error, Result};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    _pad: u32,
    a: f32,
    b: f32,
}

const FILL: Kernel = Kernel {
    shader: Shader::Elementwise,
    entry: "fill",
    bindings: &[Access::Uniform, Access::ReadWrite],
    workgroup: 256,
};
const AFFINE: Kernel = Kernel {
    shader: Shader::Elementwise,
    entry: "affine",
    bindings: &[Access::Uniform, Access::ReadWrite],
    workgroup: 256,
};
const AXPY: Kernel = Kernel {
    shader: Shader::Elementwise,
    entry: "axpy",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 256,
};

fn unary(r: &mut Recorder<'_>, kernel: &Kernel, y: &Tensor, a: f32, b: f32) -> Result<()> {
    for c in r.gpu().chunks(y.len(), 1, 4)? {
        let p = Params {
            n: c.len as u32,
            _pad: 0,
            a,
            b,
        };
        r.dispatch(
            kernel,
            &[],
            &p,
            &[y.bind_range(c.start, c.len)],
            c.len as u32,
        )?;
    }
    Ok(())
}

/// Record `y[i] = value` for every element (f32 tensors).
pub fn fill(r: &mut Recorder<'_>, y: &Tensor, value: f32) -> Result<()> {
    unary(r, &FILL, y, value, 0.0)
}

/// Record `y[i] = a * y[i] + b`.
pub fn affine(r: &mut Recorder<'_>, y: &Tensor, a: f32, b: f32) -> Result<()> {
    unary(r, &AFFINE, y, a, b)
}

/// Record `z[i] += a * x[i]`.
pub fn axpy(r: &mut Recorder<'_>, a: f32, x: &Tensor, z: &Tensor) -> Result<()> {
    if x.len() != z.len() {
        return Err(Error::Invalid(format!(
            "axpy: {:?} and {:?} differ in size",
            x.shape(),
            z.shape()
        )));
    }
    for c in r.gpu().chunks(z.len(), 1, 4)? {
        let p = Params {
            n: c.len as u32,
            _pad: 0,
            a,
            b: 0.0,
        };
        r.dispatch(
            &AXPY,
            &[],
            &p,
            &[x.bind_range(c.start, c.len), z.bind_range(c.start, c.len)],
            c.len as u32,
        )?;
    }
    Ok(())
}

// Shared by matmul.wgsl and matmul_subgroup.wgsl (the shader table puts this file in front of
// each): the parameters every matrix-product entry point takes, the transpose switches and the
// scalar operand bindings. C[m, n] = op(A) op(B) (+ bias[n]) (+ beta * C); TA = 1 means A is
// stored [k, m], TB = 1 means B is stored [n, k]; everything is row-major.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // bit 0: add bias[n]
    flags: u32,
    // C = product + beta * C when beta != 0 (C is not read otherwise, so poison never leaks)
    beta: f32,
    // products in the batch (each kernel's file says how its grid covers them)
    batch: u32,
    _pad0: u32,
    _pad1: u32,
    // Row strides of A, B and C as stored (k or m for A, n or k for B, n for C when dense).
    lda: u32,
    ldb: u32,
    ldc: u32,
    _pad2: u32,
    // First element of product 0 in A, B and C, and the distance to the next product's.
    a_off: u32,
    b_off: u32,
    c_off: u32,
    _pad3: u32,
    a_batch: u32,
    b_batch: u32,
    c_batch: u32,
    _pad4: u32,
}

override TA: u32 = 0u;
override TB: u32 = 0u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

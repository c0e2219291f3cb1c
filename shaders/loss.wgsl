// Softmax cross-entropy over [rows, cols] logits with integer labels and the per-row argmax
// prediction. A label < 0 is ignored; so is a label >= cols, which the f64 reference rejects but
// a kernel cannot report (the model maps every class outside the 20 to -1 anyway).
//
// - ce_rows: one invocation per row: with w = class_w[label], the row's weighted loss
//   w (max + log(sum exp) - logit[label]) and unscaled gradient w (softmax - onehot) (zeros for
//   an ignored row), plus (loss, w) in rowstat[2 * row ..]. The caller sums rowstat in
//   fixed-order blocks. Unit weights give the plain mean.
// - ce_finish: one invocation per logit: grad *= 1 / sum w; invocation 0 also writes the mean
//   loss. No valid label at all (or a zero weight sum) gives loss 0 and a zero gradient, as the
//   reference (PyTorch's weighted mean: sum w l / sum w).
// - argmax_rows: one invocation per row: the first column attaining the row's maximum.

struct Params {
    rows: u32,
    cols: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;

fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read> labels: array<i32>;
@group(0) @binding(3) var<storage, read_write> grad: array<f32>;
@group(0) @binding(4) var<storage, read_write> rowstat: array<f32>;
@group(0) @binding(5) var<storage, read> class_w: array<f32>;

// One invocation: one row's loss and unscaled gradient.
@compute @workgroup_size(WG)
fn ce_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = linear_id(gid, nwg);
    if row >= params.rows {
        return;
    }
    let c = params.cols;
    let at = row * c;
    let label = labels[row];
    if label < 0 || u32(label) >= c {
        for (var k = 0u; k < c; k++) {
            grad[at + k] = 0.0;
        }
        rowstat[2u * row] = 0.0;
        rowstat[2u * row + 1u] = 0.0;
        return;
    }
    var m = logits[at];
    for (var k = 1u; k < c; k++) {
        m = max(m, logits[at + k]);
    }
    var s = 0.0;
    for (var k = 0u; k < c; k++) {
        s += exp(logits[at + k] - m);
    }
    let l = u32(label);
    let w = class_w[l];
    let inv_s = w / s;
    for (var k = 0u; k < c; k++) {
        grad[at + k] = exp(logits[at + k] - m) * inv_s;
    }
    grad[at + l] -= w;
    rowstat[2u * row] = w * (m + log(s) - logits[at + l]);
    rowstat[2u * row + 1u] = w;
}

@group(0) @binding(1) var<storage, read> totals: array<f32>;
@group(0) @binding(2) var<storage, read_write> fgrad: array<f32>;
@group(0) @binding(3) var<storage, read_write> loss: array<f32>;

// One invocation: one logit's gradient divided by the number of valid rows.
@compute @workgroup_size(WG)
fn ce_finish(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    let count = totals[1];
    let inv = select(0.0, 1.0 / count, count > 0.0);
    if i == 0u {
        loss[0] = totals[0] * inv;
        loss[1] = count;
    }
    if i >= params.rows * params.cols {
        return;
    }
    fgrad[i] *= inv;
}

@group(0) @binding(1) var<storage, read> alogits: array<f32>;
@group(0) @binding(2) var<storage, read_write> pred: array<u32>;

// One invocation: the predicted class of one row (first maximum).
@compute @workgroup_size(WG)
fn argmax_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = linear_id(gid, nwg);
    if row >= params.rows {
        return;
    }
    let at = row * params.cols;
    var best = alogits[at];
    var arg = 0u;
    for (var k = 1u; k < params.cols; k++) {
        let v = alogits[at + k];
        if v > best {
            best = v;
            arg = k;
        }
    }
    pred[row] = arg;
}

// Lazy quadruplet loss of one tuple (SPEC.md 5) and its gradient, on plain Euclidean distances:
//   L = max_i [min_j |a - p_j| + m1 - |a - n_i|]_+ + max_i [min_j |a - p_j| + m2 - |n* - n_i|]_+,
// or, with params.mean = 1, PointNetVLAD's non-lazy quadruplet loss, each max_i a mean over the
// negatives.
// Rows of desc ([rows, dim]): anchor 0, positives 1..=P, negatives, then the other negative n*.
// Subgradients as the reference (cpu::loss): the first index attaining a min or max, a hinge
// passes gradient only where it is > 0, a distance of exactly 0 has gradient 0.
//
// One invocation per descriptor component c: each recomputes the (tiny) distances, so all agree
// on the winners without any communication, and writes grad[r, c] = scale dL/ddesc[r, c] for
// every row r; invocation 0 also writes the loss.

struct Params {
    dim: u32,
    n_pos: u32,
    n_neg: u32,
    // 0: the lazy loss (max over the negatives), 1: the mean over the negatives
    mean: u32,
    margin1: f32,
    margin2: f32,
    // multiplies the gradient (e.g. 1 / tuples in a batch)
    scale: f32,
    _pad1: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> loss: array<f32>;
@group(0) @binding(2) var<storage, read_write> grad: array<f32>;
@group(0) @binding(3) var<storage, read> desc: array<f32>;

fn dist(a: u32, b: u32) -> f32 {
    let dim = params.dim;
    var s = 0.0;
    for (var c = 0u; c < dim; c++) {
        let t = desc[a * dim + c] - desc[b * dim + c];
        s += t * t;
    }
    return sqrt(s);
}

// The winning negative and the hinge value of one term, comparing from row `origin`.
fn term(dp: f32, margin: f32, origin: u32) -> vec2<f32> {
    let first = 1u + params.n_pos;
    var best = first;
    var value = -1.0;
    for (var ng = first; ng < first + params.n_neg; ng++) {
        let hinge = max(dp + margin - dist(origin, ng), 0.0);
        if hinge > value {
            value = hinge;
            best = ng;
        }
    }
    return vec2<f32>(f32(best), value);
}

// Contribution to row r, component c, of s d|x_a - x_b| / dx (and its negative to row b).
fn pair(r: u32, c: u32, a: u32, b: u32, d: f32, s: f32) -> f32 {
    if d == 0.0 {
        return 0.0;
    }
    let g = s * (desc[a * params.dim + c] - desc[b * params.dim + c]) / d;
    return select(0.0, g, r == a) - select(0.0, g, r == b);
}

// The non-lazy loss: every negative's hinge, each weighted 1 / n_neg, for component c.
fn mean_terms(c: u32, rows: u32, best_pos: u32, dp: f32) {
    let dim = params.dim;
    let other = rows - 1u;
    let first = 1u + params.n_pos;
    let w = 1.0 / f32(params.n_neg);
    var total = 0.0;
    for (var r = 0u; r < rows; r++) {
        grad[r * dim + c] = 0.0;
    }
    for (var ng = first; ng < first + params.n_neg; ng++) {
        let d1 = dist(0u, ng);
        let d2 = dist(other, ng);
        let h1 = dp + params.margin1 - d1;
        let h2 = dp + params.margin2 - d2;
        total += max(h1, 0.0) + max(h2, 0.0);
        for (var r = 0u; r < rows; r++) {
            var g = 0.0;
            if h1 > 0.0 {
                g += pair(r, c, 0u, best_pos, dp, w) + pair(r, c, 0u, ng, d1, -w);
            }
            if h2 > 0.0 {
                g += pair(r, c, 0u, best_pos, dp, w) + pair(r, c, other, ng, d2, -w);
            }
            grad[r * dim + c] += params.scale * g;
        }
    }
    if c == 0u {
        loss[0] = w * total;
    }
}

@compute @workgroup_size(WG)
fn quadruplet(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let dim = params.dim;
    if c >= dim {
        return;
    }
    let rows = 2u + params.n_pos + params.n_neg;
    let other = rows - 1u;
    var best_pos = 1u;
    for (var p = 1u; p <= params.n_pos; p++) {
        if dist(0u, p) < dist(0u, best_pos) {
            best_pos = p;
        }
    }
    let dp = dist(0u, best_pos);
    if params.mean != 0u {
        mean_terms(c, rows, best_pos, dp);
        return;
    }
    let t1 = term(dp, params.margin1, 0u);
    let t2 = term(dp, params.margin2, other);
    if c == 0u {
        loss[0] = t1.y + t2.y;
    }
    let n1 = u32(t1.x);
    let n2 = u32(t2.x);
    let d1 = dist(0u, n1);
    let d2 = dist(other, n2);
    for (var r = 0u; r < rows; r++) {
        var g = 0.0;
        if t1.y > 0.0 {
            g += pair(r, c, 0u, best_pos, dp, 1.0) + pair(r, c, 0u, n1, d1, -1.0);
        }
        if t2.y > 0.0 {
            g += pair(r, c, 0u, best_pos, dp, 1.0) + pair(r, c, other, n2, d2, -1.0);
        }
        grad[r * dim + c] = params.scale * g;
    }
}

//! Max-pooling over pool neighbours, nearest upsampling and concatenation (f64 reference;
//! KEYS.md 5.3 and 3.3).
//!
//! - Max-pool (the shortcut of strided resnet blocks): a ZERO row is appended at the shadow index
//!   `Ns`, rows are gathered through the pool matrix `[Nq, H]` and the max is taken over `H`.
//!   So a row with a shadow entry is clipped at 0 per channel, as in the reference. The backward
//!   pass routes each output gradient to the argmax: the first column attaining the max; when
//!   that column is the zero shadow row the gradient goes nowhere.
//! - Nearest upsampling: the features of column 0 of the upsample matrix `[Nf, H]` (the
//!   nearest coarse point); a shadow gives a zero row. The backward pass scatter-adds.
//! - Concatenation along channels (`[upsampled, skip]` in the decoder) and along rows (the
//!   head's token concatenation), with their splitting backward passes.

/// Max-pool output and the source of each maximum.
#[derive(Clone, Debug, PartialEq)]
pub struct MaxPool {
    /// `[Nq, C]`.
    pub y: Vec<f64>,
    /// Support row that gave each maximum, `[Nq, C]`; `Ns` when the zero shadow row won.
    pub argmax: Vec<u32>,
}

/// Max over the pool neighbours with a zero shadow row (`x` is `[Ns, C]` without it).
///
/// # Panics
/// If `pools` is not `[Nq, width]` with `width > 0`, or an index exceeds `Ns`.
pub fn max_pool_fwd(x: &[f64], c: usize, pools: &[u32], width: usize) -> MaxPool {
    assert!(width > 0, "max_pool: empty pool rows");
    assert_eq!(
        pools.len() % width,
        0,
        "max_pool: pools must be [Nq, {width}]"
    );
    assert_eq!(x.len() % c.max(1), 0, "max_pool: x must be [Ns, {c}]");
    let ns = x.len() / c.max(1);
    let nq = pools.len() / width;
    let mut y = vec![f64::NEG_INFINITY; nq * c];
    let mut argmax = vec![0u32; nq * c];
    for (i, row) in pools.chunks_exact(width).enumerate() {
        let (yi, ai) = (&mut y[i * c..(i + 1) * c], &mut argmax[i * c..(i + 1) * c]);
        for &s in row {
            let s = s as usize;
            assert!(s <= ns, "max_pool: index {s} exceeds the shadow index {ns}");
            for ch in 0..c {
                let v = if s < ns { x[s * c + ch] } else { 0.0 };
                // Strict `>`: the first column attaining the max keeps it.
                if v > yi[ch] {
                    yi[ch] = v;
                    ai[ch] = s as u32;
                }
            }
        }
    }
    MaxPool { y, argmax }
}

/// Max-pool backward: `dx[argmax] += dy`; shadow maxima drop their gradient.
pub fn max_pool_bwd(argmax: &[u32], dy: &[f64], c: usize, ns: usize) -> Vec<f64> {
    assert_eq!(
        argmax.len(),
        dy.len(),
        "max_pool_bwd: argmax and dy differ in length"
    );
    let mut dx = vec![0.0; ns * c];
    for (idx, (&s, &g)) in argmax.iter().zip(dy).enumerate() {
        let s = s as usize;
        if s < ns {
            dx[s * c + idx % c] += g;
        }
    }
    dx
}

/// Nearest upsampling: row `i` of the output is `x[upsamples[i, 0]]`, or zero for a shadow.
/// `x` is the coarse `[Ns, C]`; `upsamples` is `[Nf, width]`.
pub fn nearest_upsample_fwd(x: &[f64], c: usize, upsamples: &[u32], width: usize) -> Vec<f64> {
    assert!(width > 0, "nearest_upsample: empty rows");
    let ns = x.len() / c.max(1);
    let nf = upsamples.len() / width;
    let mut y = vec![0.0; nf * c];
    for i in 0..nf {
        let s = upsamples[i * width] as usize;
        assert!(
            s <= ns,
            "nearest_upsample: index {s} exceeds the shadow index {ns}"
        );
        if s < ns {
            y[i * c..(i + 1) * c].copy_from_slice(&x[s * c..(s + 1) * c]);
        }
    }
    y
}

/// Nearest upsampling backward: scatter-add each fine row's gradient to its coarse source.
pub fn nearest_upsample_bwd(
    dy: &[f64],
    c: usize,
    upsamples: &[u32],
    width: usize,
    ns: usize,
) -> Vec<f64> {
    let mut dx = vec![0.0; ns * c];
    for (i, gi) in dy.chunks_exact(c.max(1)).enumerate() {
        let s = upsamples[i * width] as usize;
        if s < ns {
            for (acc, g) in dx[s * c..(s + 1) * c].iter_mut().zip(gi) {
                *acc += g;
            }
        }
    }
    dx
}

/// Concatenation along channels: `[N, Ca] ++ [N, Cb] -> [N, Ca + Cb]`.
pub fn concat_channels_fwd(a: &[f64], ca: usize, b: &[f64], cb: usize) -> Vec<f64> {
    let n = a.len().checked_div(ca).unwrap_or(b.len() / cb.max(1));
    assert!(
        a.len() == n * ca && b.len() == n * cb,
        "concat: row counts differ"
    );
    let mut y = Vec::with_capacity(n * (ca + cb));
    for i in 0..n {
        y.extend_from_slice(&a[i * ca..(i + 1) * ca]);
        y.extend_from_slice(&b[i * cb..(i + 1) * cb]);
    }
    y
}

/// Backward of [`concat_channels_fwd`]: splits `dy` into `(da, db)`.
pub fn concat_channels_bwd(dy: &[f64], ca: usize, cb: usize) -> (Vec<f64>, Vec<f64>) {
    let c = ca + cb;
    let n = dy.len() / c.max(1);
    let mut da = Vec::with_capacity(n * ca);
    let mut db = Vec::with_capacity(n * cb);
    for row in dy.chunks_exact(c.max(1)) {
        da.extend_from_slice(&row[..ca]);
        db.extend_from_slice(&row[ca..]);
    }
    (da, db)
}

/// Concatenation along rows (tokens) of matrices with equal width: just the parts in order.
pub fn concat_rows_fwd(parts: &[&[f64]]) -> Vec<f64> {
    parts.concat()
}

/// Backward of [`concat_rows_fwd`]: splits `dy` into pieces of `lens[t]` entries.
pub fn concat_rows_bwd(dy: &[f64], lens: &[usize]) -> Vec<Vec<f64>> {
    assert_eq!(
        lens.iter().sum::<usize>(),
        dy.len(),
        "concat_rows_bwd: lengths do not add up"
    );
    let mut out = Vec::with_capacity(lens.len());
    let mut at = 0;
    for &l in lens {
        out.push(dy[at..at + l].to_vec());
        at += l;
    }
    out
}

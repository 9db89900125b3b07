//! The few-row kernel with int8 inputs: `x W^T` where the inputs are rounded to int8 in blocks of
//! [`ACT_BLOCK`] values (one f32 scale per block, `max |x| / 127`) and multiplied with the int8 weights
//! of an [`Int8Weight`] as integers.
//!
//! With f32 inputs ([`super::matmul_t_int8`]) every weight is widened to f32 and every input row
//! costs one FMA per 8 weights, so a pass over a few candidates' rows is bound by the FMA ports.
//! Here AVX2's `maddubs` multiplies 32 int8 pairs in one instruction (exact: the products of
//! `|w| <= 128` and `|x| <= 127` summed in pairs fit an i16), the pairs are summed to i32 and only
//! then scaled in f32 by the weight block's and the input block's scales: no weight is widened to
//! f32, and most of the work moves from the two FMA ports to the integer units (about as many
//! instructions per row and 32 weights as with f32 inputs, spread over more ports).
//!
//! Not exact: the result differs from the f32-input kernel by the rounding of the inputs (at most half
//! a step of `max |x| / 127` per value, that is a relative error of up to 1/254 of its block's largest
//! value). Offsets (Q4_K's `-dmin * m`) are applied from the exact f32 block sums of the inputs.

use super::Int8Weight;

/// Inputs per int8 block (one f32 scale each).
pub const ACT_BLOCK: usize = 32;

/// Input rows (m, k) rounded to int8 for [`matmul_t_q8`].
#[derive(Debug, Clone)]
pub struct Int8Rows {
    /// Rows.
    pub m: usize,
    /// Values per row (a multiple of [`ACT_BLOCK`]).
    pub k: usize,
    /// The rounded values, row-major (m, k), each in -127..=127.
    pub q: Vec<i8>,
    /// One scale per block of [`ACT_BLOCK`] values, row-major (m, k / ACT_BLOCK); NaN where the block
    /// holds a NaN or an infinity (so that the result is NaN, as with f32 inputs).
    pub scale: Vec<f32>,
}

impl Int8Rows {
    /// Rounds row-major f32 `x` (m, k) to nearest (ties to even), block by block.
    pub fn quantize(x: &[f32], m: usize, k: usize) -> Self {
        assert_eq!(x.len(), m * k, "x is not (m, k)");
        assert_eq!(k % ACT_BLOCK, 0, "k is not a multiple of {ACT_BLOCK}");
        let mut q = vec![0i8; m * k];
        let mut scale = vec![0f32; m * k / ACT_BLOCK];
        for ((xb, qb), s) in x
            .chunks_exact(ACT_BLOCK)
            .zip(q.chunks_exact_mut(ACT_BLOCK))
            .zip(&mut scale)
        {
            *s = quantize_block(xb, qb);
        }
        Int8Rows { m, k, q, scale }
    }

    /// The value that input `i` (row-major) stands for.
    pub fn value(&self, i: usize) -> f32 {
        self.q[i] as f32 * self.scale[i / ACT_BLOCK]
    }
}

/// Rounds one block of [`ACT_BLOCK`] inputs into `q`; returns its scale (0 for an all-zero block,
/// NaN where a value is not finite).
fn quantize_block(x: &[f32], q: &mut [i8]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if super::has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected at run time; both slices hold ACT_BLOCK values.
            return unsafe { avx2::quantize_block(x, q) };
        }
    }
    quantize_block_portable(x, q)
}

/// [`quantize_block`] without SIMD (the same values).
fn quantize_block_portable(x: &[f32], q: &mut [i8]) -> f32 {
    if x.iter().any(|v| !v.is_finite()) {
        return f32::NAN;
    }
    let amax = x.iter().fold(0f32, |a, v| a.max(v.abs()));
    if amax == 0.0 {
        q.fill(0);
        return 0.0;
    }
    let inv = 127.0 / amax;
    for (d, v) in q.iter_mut().zip(x) {
        // |v * inv| <= 127 up to rounding; `as` saturates
        *d = (v * inv).round_ties_even() as i8;
    }
    amax / 127.0
}

/// How the kernel feeds a weight's bytes to `maddubs` (unsigned times signed bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Form {
    /// Every value in 0..=127 (Q4_K): the weights are the unsigned operand as they are.
    UnsignedWeights,
    /// Signed values (Q5_0, Q6_K, Q8_0): `|w|` times the inputs with the weights' signs (one
    /// instruction more per row and 32 weights). Shifting the inputs to unsigned instead (`x + 128`,
    /// and the shift's terms subtracted after) was measured slower in the verdict pass: the
    /// correction costs more than the instruction saved.
    Signed,
}

/// What [`matmul_t_q8`] needs of a weight besides its values: its [`Form`] and, for a format with
/// offsets, the offsets transposed.
#[derive(Debug, Clone)]
pub(super) struct InputTerms {
    form: Form,
    /// The offsets as k / block rows of n values (column-major over the output rows, so that adding
    /// them adds whole rows of the output); none for symmetric formats.
    offsets_t: Option<Vec<f32>>,
}

impl Int8Weight {
    /// An 8-bit form of an f32 weight (n, k): blocks of [`ACT_BLOCK`] values rounded like the inputs
    /// ([`Int8Rows::quantize`]: one scale per block, `max |w| / 127`). Not exact (each value moves by
    /// up to half a step); for a weight that has no GGUF blocks, such as one with a LoRA adapter
    /// folded in. None where k is not a multiple of [`ACT_BLOCK`].
    pub fn quantize_f32(w: &[f32], n: usize, k: usize) -> Option<Self> {
        if k % ACT_BLOCK != 0 || w.len() != n * k {
            return None;
        }
        let r = Int8Rows::quantize(w, n, k);
        Some(Int8Weight::new(n, k, ACT_BLOCK, r.q, r.scale, None))
    }

    /// Whether [`matmul_t_q8`] takes this weight: blocks of 16 or 32 values over whole input blocks.
    pub fn takes_int8_inputs(&self) -> bool {
        (self.block == 16 || self.block == 32) && self.k % ACT_BLOCK == 0
    }

    /// Builds what [`matmul_t_q8`] needs besides the values (done on its first call otherwise): a
    /// scan of the values and, for a format with offsets, a transposed copy of them.
    pub fn prepare_int8_inputs(&self) {
        self.input_terms();
    }

    pub(super) fn input_terms(&self) -> &InputTerms {
        self.int8_terms.get_or_init(|| {
            let form = if self.q.iter().all(|&v| v >= 0) {
                Form::UnsignedWeights
            } else {
                Form::Signed
            };
            let bpr = self.k / self.block;
            let offsets_t = self.offset.as_ref().map(|off| {
                let mut t = vec![0f32; bpr * self.n];
                for o in 0..self.n {
                    for b in 0..bpr {
                        t[b * self.n + o] = off[o * bpr + b];
                    }
                }
                t
            });
            InputTerms { form, offsets_t }
        })
    }
}

/// `y = x w^T` for row-major f32 `x` (m, k) and an [`Int8Weight`] (n, k), with the inputs rounded to
/// int8 ([`Int8Rows`]); returns `y` (m, n). Panics where [`Int8Weight::takes_int8_inputs`] is false.
pub fn matmul_t_q8(x: &[f32], m: usize, w: &Int8Weight) -> Vec<f32> {
    assert!(
        w.takes_int8_inputs(),
        "weight blocks of {} over k {}",
        w.block,
        w.k
    );
    let (n, k) = (w.n, w.k);
    let terms = w.input_terms();
    let xq = Int8Rows::quantize(x, m, k);
    let mut yt = vec![0f32; n * m];
    if m == 0 || n == 0 {
        return yt;
    }
    let bpr = k / w.block;
    super::split_output_rows(&mut yt, m, w, |o0, out| {
        let rows = out.len() / m;
        let q = &w.q[o0 * k..(o0 + rows) * k];
        let sc = &w.scale[o0 * bpr..(o0 + rows) * bpr];
        kernel(&xq, terms.form, w.block, q, sc, out);
    });
    let mut y = super::untranspose(&yt, m, n);
    if let Some(offsets_t) = &terms.offsets_t {
        // The offsets: each times the exact f32 sum of its block's inputs.
        let sums: Vec<f32> = x.chunks_exact(w.block).map(|b| b.iter().sum()).collect();
        add_terms(&mut y, m, &sums, offsets_t);
    }
    y
}

/// `y[r, o] += sum_c coef[r, c] * terms[c, o]` for `y` (m, n), `coef` (m, cols), `terms` (cols, n).
fn add_terms(y: &mut [f32], m: usize, coef: &[f32], terms: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if super::has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { avx2::add_terms(y, m, coef, terms) };
            return;
        }
    }
    let n = y.len() / m;
    let cols = coef.len() / m;
    for (yr, cr) in y.chunks_exact_mut(n).zip(coef.chunks_exact(cols)) {
        for (c, t) in cr.iter().zip(terms.chunks_exact(n)) {
            for (v, t) in yr.iter_mut().zip(t) {
                *v += c * t;
            }
        }
    }
}

/// `out[o * m + r]` = the block-scaled dot product of weight row o with input row r (no offsets).
fn kernel(x: &Int8Rows, form: Form, block: usize, q: &[i8], sc: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if super::has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { avx2::kernel(x, form, block, q, sc, out) };
            return;
        }
    }
    let _ = form; // the portable kernel multiplies signed values either way
    scalar_kernel(x, block, q, sc, out);
}

/// The portable form of [`kernel`]: an i32 dot product per weight block, scaled in f32.
fn scalar_kernel(x: &Int8Rows, block: usize, q: &[i8], sc: &[f32], out: &mut [f32]) {
    let (m, k) = (x.m, x.k);
    let bpr = k / block;
    for o in 0..out.len() / m {
        for r in 0..m {
            let mut total = 0f32;
            for b in 0..bpr {
                let at = b * block;
                let dot: i32 = (at..at + block)
                    .map(|i| q[o * k + i] as i32 * x.q[r * k + i] as i32)
                    .sum();
                let xs = x.scale[(r * k + at) / ACT_BLOCK];
                total += dot as f32 * (sc[o * bpr + b] * xs);
            }
            out[o * m + r] = total;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Form, Int8Rows, ACT_BLOCK};

    /// [`super::add_terms`]: 8 outputs at a time for every row, so that each slice of the terms
    /// is read from memory once (and from L1 for the other rows).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn add_terms(y: &mut [f32], m: usize, coef: &[f32], terms: &[f32]) {
        let n = y.len() / m;
        let cols = coef.len() / m;
        assert!(y.len() == m * n && coef.len() == m * cols && terms.len() >= cols * n);
        let (yp, cp, tp) = (y.as_mut_ptr(), coef.as_ptr(), terms.as_ptr());
        let body = n / 8 * 8;
        let mut o = 0;
        while o < body {
            for r in 0..m {
                let mut acc = _mm256_loadu_ps(yp.add(r * n + o));
                for c in 0..cols {
                    let t = _mm256_loadu_ps(tp.add(c * n + o));
                    acc = _mm256_fmadd_ps(_mm256_set1_ps(*cp.add(r * cols + c)), t, acc);
                }
                _mm256_storeu_ps(yp.add(r * n + o), acc);
            }
            o += 8;
        }
        for o in body..n {
            for r in 0..m {
                for c in 0..cols {
                    *yp.add(r * n + o) += *cp.add(r * cols + c) * *tp.add(c * n + o);
                }
            }
        }
    }

    /// [`super::quantize_block`] on 8 lanes at a time (the conversion rounds to nearest, ties to even).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn quantize_block(x: &[f32], q: &mut [i8]) -> f32 {
        assert!(x.len() == ACT_BLOCK && q.len() == ACT_BLOCK);
        let p = x.as_ptr();
        let v = [0, 8, 16, 24].map(|i| _mm256_loadu_ps(p.add(i)));
        // v * 0 is NaN exactly where v is NaN or infinite
        let zero = _mm256_setzero_ps();
        let bad = v
            .iter()
            .fold(zero, |a, &x| _mm256_add_ps(a, _mm256_mul_ps(x, zero)));
        let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
        let m = v
            .iter()
            .fold(zero, |a, &x| _mm256_max_ps(a, _mm256_and_ps(x, abs_mask)));
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), _mm256_add_ps(m, bad));
        if lanes.iter().any(|l| l.is_nan()) {
            return f32::NAN;
        }
        let amax = lanes.iter().fold(0f32, |a, &b| a.max(b));
        if amax == 0.0 {
            q.fill(0);
            return 0.0;
        }
        let inv = _mm256_set1_ps(127.0 / amax);
        let i = v.map(|x| _mm256_cvtps_epi32(_mm256_mul_ps(x, inv)));
        // packs interleave the 128-bit lanes: put the 4-byte groups back in order
        let p16a = _mm256_packs_epi32(i[0], i[1]);
        let p16b = _mm256_packs_epi32(i[2], i[3]);
        let p8 = _mm256_packs_epi16(p16a, p16b);
        let ordered = _mm256_permutevar8x32_epi32(p8, _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7));
        _mm256_storeu_si256(q.as_mut_ptr() as *mut __m256i, ordered);
        amax / 127.0
    }

    /// Input rows per group: each keeps one accumulator, next to the weight vector, its absolute
    /// value, the weight scales and the temporaries (within the 16 ymm registers).
    const GROUP: usize = 6;

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn kernel(
        x: &Int8Rows,
        form: Form,
        block: usize,
        q: &[i8],
        sc: &[f32],
        out: &mut [f32],
    ) {
        let (m, k) = (x.m, x.k);
        let n = out.len() / m;
        let bpr = k / block;
        assert!(q.len() >= n * k && sc.len() >= n * bpr);
        assert!(x.q.len() == m * k && x.scale.len() == m * k / ACT_BLOCK);
        // the input scales broadcast once, so that the inner loop multiplies from memory
        let xsv: Vec<__m256> = x.scale.iter().map(|&s| _mm256_set1_ps(s)).collect();
        let xp = x.q.as_ptr();
        for o in 0..n {
            let (qp, sp) = (q.as_ptr().add(o * k), sc.as_ptr().add(o * bpr));
            let dst = &mut out[o * m..(o + 1) * m];
            let mut r = 0;
            while r < m {
                let take = (m - r).min(GROUP);
                macro_rules! go {
                    ($($r:literal)*) => {
                        match (take, block, form) {
                            $(($r, 32, Form::Signed) => rows::<$r, 32, SIGNED>(k, xp, &xsv, r, qp, sp, dst),
                              ($r, 16, Form::Signed) => rows::<$r, 16, SIGNED>(k, xp, &xsv, r, qp, sp, dst),
                              ($r, 32, Form::UnsignedWeights) => rows::<$r, 32, UNSIGNED_W>(k, xp, &xsv, r, qp, sp, dst),
                              ($r, 16, Form::UnsignedWeights) => rows::<$r, 16, UNSIGNED_W>(k, xp, &xsv, r, qp, sp, dst),)*
                            _ => unreachable!(),
                        }
                    };
                }
                go!(1 2 3 4 5 6);
                r += take;
            }
        }
    }

    /// [`Form`] as a const parameter of [`rows`].
    const SIGNED: u8 = 0;
    const UNSIGNED_W: u8 = 1;

    /// Input rows `r0..r0 + R` (int8 values at `xp`, rows of `k`) against one weight row (`qp`, its
    /// block scales `sp`).
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn rows<const R: usize, const BLOCK: usize, const FORM: u8>(
        k: usize,
        xp: *const i8,
        xsv: &[__m256],
        r0: usize,
        qp: *const i8,
        sp: *const f32,
        dst: &mut [f32],
    ) {
        let chunks = k / ACT_BLOCK;
        let xq = xp.add(r0 * k);
        let xs = xsv.as_ptr().add(r0 * chunks);
        let ones = _mm256_set1_epi16(1);
        let mut acc = [_mm256_setzero_ps(); R];
        for c in 0..chunks {
            let wv = _mm256_loadu_si256(qp.add(c * ACT_BLOCK) as *const __m256i);
            let wa = _mm256_abs_epi8(wv);
            // the weight scales of the chunk's 32 values: lanes 0-3 hold values 0-15, 4-7 16-31
            let ws = if BLOCK == 32 {
                _mm256_set1_ps(*sp.add(c))
            } else {
                _mm256_insertf128_ps(
                    _mm256_castps128_ps256(_mm_set1_ps(*sp.add(2 * c))),
                    _mm_set1_ps(*sp.add(2 * c + 1)),
                    1,
                )
            };
            for (j, a) in acc.iter_mut().enumerate() {
                let xv = _mm256_loadu_si256(xq.add(j * k + c * ACT_BLOCK) as *const __m256i);
                // unsigned * signed bytes: w * x, or |w| * (x with w's sign) = w * x
                let p16 = if FORM == UNSIGNED_W {
                    _mm256_maddubs_epi16(wv, xv)
                } else {
                    _mm256_maddubs_epi16(wa, _mm256_sign_epi8(xv, wv))
                };
                let p32 = _mm256_madd_epi16(p16, ones);
                let s = _mm256_mul_ps(ws, *xs.add(j * chunks + c));
                *a = _mm256_fmadd_ps(_mm256_cvtepi32_ps(p32), s, *a);
            }
        }
        for (j, &v) in acc.iter().enumerate() {
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
            let s = _mm_hadd_ps(s, s);
            let s = _mm_hadd_ps(s, s);
            dst[r0 + j] = _mm_cvtss_f32(s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A random weight with values in `-range..range` (the whole i8 range for 128).
    fn weight_in(
        n: usize,
        k: usize,
        block: usize,
        offset: bool,
        range: i32,
        seed: u64,
    ) -> Int8Weight {
        let mut s = seed;
        let mut rnd = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u32
        };
        let q: Vec<i8> = (0..n * k)
            .map(|_| ((rnd() % (2 * range as u32)) as i32 - range) as i8)
            .collect();
        let scale: Vec<f32> = (0..n * k / block)
            .map(|_| 1e-3 * (1 + rnd() % 100) as f32)
            .collect();
        let offset = offset.then(|| {
            (0..n * k / block)
                .map(|_| 1e-2 * (rnd() % 100) as f32 - 0.5)
                .collect()
        });
        Int8Weight::new(n, k, block, q, scale, offset)
    }

    fn weight(n: usize, k: usize, block: usize, offset: bool, seed: u64) -> Int8Weight {
        weight_in(n, k, block, offset, 128, seed)
    }

    fn inputs(m: usize, k: usize) -> Vec<f32> {
        (0..m * k)
            .map(|i| ((i as f32) * 0.37).sin() * (1.0 + (i % 11) as f32))
            .collect()
    }

    /// `x_q . w` in f64 from the rounded inputs: what the kernel computes up to f32 summation order.
    fn reference(xq: &Int8Rows, w: &Int8Weight, x: &[f32]) -> Vec<f64> {
        let (m, k, n) = (xq.m, xq.k, w.n);
        let mut y = vec![0f64; m * n];
        for r in 0..m {
            for o in 0..n {
                let mut t = 0f64;
                for i in 0..k {
                    let b = (o * k + i) / w.block;
                    t += xq.value(r * k + i) as f64 * (w.q[o * k + i] as f64 * w.scale[b] as f64);
                    if let Some(off) = &w.offset {
                        t += x[r * k + i] as f64 * off[b] as f64;
                    }
                }
                y[r * n + o] = t;
            }
        }
        y
    }

    #[test]
    fn rounding_keeps_every_value_within_half_a_step() {
        let (m, k) = (3, 96);
        let mut x = inputs(m, k);
        x[64..96].iter_mut().for_each(|v| *v = 0.0);
        let xq = Int8Rows::quantize(&x, m, k);
        for (i, &v) in x.iter().enumerate() {
            let step = xq.scale[i / ACT_BLOCK];
            assert!((xq.value(i) - v).abs() <= 0.5 * step * 1.0001, "{i}: {v}");
            assert!(xq.q[i] >= -127);
        }
        // an all-zero block has scale 0 and zero values
        assert_eq!(xq.scale[2], 0.0);
        assert!(xq.q[64..96].iter().all(|&v| v == 0));
        // a NaN or an infinity poisons its block's scale, so the result is not finite
        x[5] = f32::NAN;
        x[100] = f32::INFINITY;
        let xq = Int8Rows::quantize(&x, m, k);
        assert!(xq.scale[0].is_nan() && xq.scale[100 / ACT_BLOCK].is_nan());
        assert!(xq.scale[1].is_finite());
        let w = weight(4, k, 32, false, 3);
        let y = matmul_t_q8(&x, m, &w);
        assert!(
            y[0].is_nan() && y[w.n].is_nan(),
            "rows 0 and 1 meet the bad blocks"
        );
        assert!(y[2 * w.n..].iter().all(|v| v.is_finite()));
    }

    #[test]
    fn simd_rounding_equals_the_portable_one() {
        let x = inputs(4, 128);
        let mut special = x.clone();
        special[..32].iter_mut().for_each(|v| *v = 0.0);
        special[40] = f32::NAN;
        special[70] = f32::NEG_INFINITY;
        special[100] = 1e-30;
        for xs in [&x, &special] {
            for b in xs.chunks_exact(ACT_BLOCK) {
                let (mut a, mut p) = ([0i8; ACT_BLOCK], [0i8; ACT_BLOCK]);
                let (sa, sp) = (
                    quantize_block(b, &mut a),
                    quantize_block_portable(b, &mut p),
                );
                assert!(sa == sp || (sa.is_nan() && sp.is_nan()), "{sa} vs {sp}");
                if !sa.is_nan() {
                    assert_eq!(a, p);
                }
            }
        }
    }

    #[test]
    fn kernel_matches_the_rounded_reference_for_every_block_and_row_count() {
        let k = 256;
        // range 128 and 32 (Q8_0's, Q5_0's values): the signed form; 0 (values 0..16, Q4_K's):
        // unsigned weights
        for (block, offset, range) in [
            (32, false, 128),
            (32, true, 128),
            (16, false, 128),
            (32, false, 32),
            (32, true, 16),
            (16, false, 32),
            (32, true, 0),
            (32, false, 0),
        ] {
            let r = if range == 0 { 128 } else { range };
            let mut w = weight_in(9, k, block, offset, r, block as u64 + range as u64);
            if range == 0 {
                let q = w.q.iter().map(|v| v.rem_euclid(16)).collect();
                w = Int8Weight::new(w.n, k, block, q, w.scale.clone(), w.offset.clone());
            }
            let form = w.input_terms().form;
            let unsigned = if range == 0 {
                Form::UnsignedWeights
            } else {
                Form::Signed
            };
            assert_eq!(form, unsigned);
            for m in [1, 2, 5, 6, 7, 13] {
                let x = inputs(m, k);
                let xq = Int8Rows::quantize(&x, m, k);
                let y = matmul_t_q8(&x, m, &w);
                let r = reference(&xq, &w, &x);
                for (a, b) in y.iter().zip(&r) {
                    assert!(
                        (*a as f64 - b).abs() < 1e-4 * (1.0 + b.abs()),
                        "block {block} offset {offset} range {range} m {m}: {a} vs {b}"
                    );
                }
                // the dispatched (SIMD) kernel and the portable one compute the same raw products
                // (every form the values allow: the signed one always)
                for f in [Form::Signed, form] {
                    let (mut a, mut p) = (vec![0f32; w.n * m], vec![0f32; w.n * m]);
                    kernel(&xq, f, block, &w.q, &w.scale, &mut a);
                    scalar_kernel(&xq, block, &w.q, &w.scale, &mut p);
                    for (a, p) in a.iter().zip(&p) {
                        assert!((a - p).abs() < 1e-4 * (1.0 + p.abs()), "{a} vs {p}");
                    }
                }
            }
        }
    }

    #[test]
    fn result_is_near_the_f32_input_kernel() {
        let (m, k) = (5, 640);
        let w = weight(33, k, 32, true, 11);
        let x = inputs(m, k);
        let exact = super::super::matmul_t_int8(&x, m, &w);
        let approx = matmul_t_q8(&x, m, &w);
        // each product's error is below half an input step times |w|: bound the sum of them
        let xq = Int8Rows::quantize(&x, m, k);
        for r in 0..m {
            for o in 0..w.n {
                let bound: f64 = (0..k)
                    .map(|i| {
                        let b = (o * k + i) / w.block;
                        0.5 * xq.scale[(r * k + i) / ACT_BLOCK] as f64
                            * (w.q[o * k + i] as f64 * w.scale[b] as f64).abs()
                    })
                    .sum();
                let (a, e) = (approx[r * w.n + o] as f64, exact[r * w.n + o] as f64);
                assert!(
                    (a - e).abs() <= bound + 1e-4 * (1.0 + e.abs()),
                    "{a} vs {e}"
                );
            }
        }
    }

    #[test]
    fn an_f32_weight_rounds_to_within_half_a_step() {
        let (n, k) = (3, 64);
        let w = inputs(n, k);
        let q = Int8Weight::quantize_f32(&w, n, k).unwrap();
        for (i, &v) in w.iter().enumerate() {
            assert!(
                (q.value(i) - v).abs() <= 0.5 * q.scale[i / 32] * 1.0001,
                "{i}"
            );
        }
        assert!(Int8Weight::quantize_f32(&w[..n * 48], n, 48).is_none());
    }

    #[test]
    fn supports_only_whole_blocks() {
        assert!(weight(2, 64, 32, false, 1).takes_int8_inputs());
        assert!(weight(2, 64, 16, false, 1).takes_int8_inputs());
        let mut w = weight(2, 48, 16, false, 1);
        assert!(!w.takes_int8_inputs());
        w.block = 48;
        assert!(!w.takes_int8_inputs());
    }
}

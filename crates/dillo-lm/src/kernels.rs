//! A CPU kernel for `x W^T` with few rows (decision-time verdicts, batched decoding).
//!
//! gemm packs the whole weight matrix into its micro-kernel layout on every call, which for a handful
//! of rows costs several times the multiplication itself (measured: ~2/3 of a 5-candidate verdict pass
//! on the 270M backbone). Here each weight row is read once, straight from memory, and multiplied with
//! all input rows, which stay in L1; the output columns are split across the rayon threads.
//! The results equal gemm's up to float rounding (another summation order).
//!
//! [`Int8Weight`] keeps a GGUF-quantized weight (Q8_0, Q5_0, Q4_K, Q6_K) as int8 values with one f32
//! scale (and, for Q4_K, one offset) per block: `w = fma(q, scale, offset)` reproduces the dequantized
//! f32 weight bit for bit (checked when it is built), at ~1.1-1.3 bytes per weight instead of 4. The
//! few-row kernel is memory-bound, so reading it is ~3x faster than the f32 weight, with results equal
//! to the f32 path up to summation order. Keeping Q5_0 and Q4_K as nibbles (with Q5_0's fifth bits)
//! instead reads a third fewer bytes, but was measured slower at every row count, from cache and
//! from memory: unpacking the nibbles costs more instructions per weight than the bytes save.
//!
//! [`matmul_t_q8`] is the same kernel with the inputs rounded to int8 (per block of 32, see
//! [`Int8Rows`]) and multiplied as integers, no weight widened to f32; not exact. It
//! runs where a backbone asks for it (`Backbone::set_int8_inputs`), never for inputs with gradients.

use candle_core::quantized::GgmlDType;
use rayon::prelude::*;

mod q8;
pub use q8::{matmul_t_q8, Int8Rows, ACT_BLOCK};

/// Whether this x86-64 CPU has AVX2 and FMA, which every SIMD kernel here needs (detected at run
/// time; the result is cached by the standard library).
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// Inputs with at most this many rows use [`matmul_t_small`] at inference.
pub const SMALL_ROWS: usize = 16;

/// Inputs with at most this many rows use [`matmul_t_int8`] where the weight has an int8 form:
/// it reads ~1.1-1.3 bytes per weight where gemm reads 4 and packs them on every call, and it
/// widens each weight once however many rows there are (see `examples/kernel_timing.rs`).
pub const INT8_ROWS: usize = 64;

/// The most rows that the few-row kernels take, with (`int8`) or without an int8 weight.
pub fn row_limit(int8: bool) -> usize {
    if int8 {
        INT8_ROWS
    } else {
        SMALL_ROWS
    }
}

/// Whether the few-row kernels are used: on unless `DILLO_FEW_ROW_KERNELS=0` (read once; for A/B
/// measurements against plain gemm in one binary).
pub fn enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("DILLO_FEW_ROW_KERNELS").map_or(true, |v| v != "0"))
}

/// `y = x w^T` for row-major f32 `x` (m, k) and `w` (n, k); returns row-major `y` (m, n).
pub fn matmul_t_small(x: &[f32], m: usize, k: usize, w: &[f32], n: usize) -> Vec<f32> {
    assert_eq!(x.len(), m * k, "x is not (m, k)");
    assert_eq!(w.len(), n * k, "w is not (n, k)");
    // y^T (n, m): each output column's m values are contiguous, so threads write disjoint slices.
    let mut yt = vec![0f32; n * m];
    if m == 0 || n == 0 {
        return yt;
    }
    let threads = candle_core::utils::get_num_threads().max(1);
    // Work per thread in whole weight rows; small matrices stay on one thread.
    let rows_per_task = if threads == 1 || n * k < 1 << 16 {
        n
    } else {
        n.div_ceil(threads)
    };
    let kernel = pick_kernel();
    if rows_per_task >= n {
        kernel(x, m, k, w, &mut yt);
    } else {
        yt.par_chunks_mut(rows_per_task * m)
            .zip(w.par_chunks(rows_per_task * k))
            .for_each(|(out, wc)| kernel(x, m, k, wc, out));
    }
    untranspose(&yt, m, n)
}

/// `y` (m, n) from the kernels' output-major `yt` (n, m). Row by row, so that the writes are
/// contiguous (column by column, each of the m writes per output lands n floats from the last).
fn untranspose(yt: &[f32], m: usize, n: usize) -> Vec<f32> {
    let mut y = vec![0f32; m * n];
    for (r, row) in y.chunks_exact_mut(n).enumerate() {
        for (o, v) in row.iter_mut().enumerate() {
            *v = yt[o * m + r];
        }
    }
    y
}

type Kernel = fn(&[f32], usize, usize, &[f32], &mut [f32]);

/// An exact int8 + per-block scale (and offset) form of a quantized weight (n, k).
#[derive(Debug, Clone)]
pub struct Int8Weight {
    /// Output rows.
    pub n: usize,
    /// Input width (a multiple of `block`).
    pub k: usize,
    /// Weights per scale: 16 or 32.
    pub block: usize,
    /// The integer values, row-major (n, k).
    pub q: Vec<i8>,
    /// One scale per block, row-major (n, k / block).
    pub scale: Vec<f32>,
    /// One offset per block (Q4_K's `-dmin * m`), or none (symmetric formats).
    pub offset: Option<Vec<f32>>,
    /// What the int8-input kernel needs besides, built on first use ([`Int8Weight::prepare_int8_inputs`]).
    int8_terms: std::sync::OnceLock<q8::InputTerms>,
}

fn f16_at(b: &[u8], at: usize) -> f32 {
    half::f16::from_le_bytes([b[at], b[at + 1]]).to_f32()
}

impl Int8Weight {
    /// Decodes the raw GGUF blocks of a weight (n, k) of type `dtype`; None for other types or shapes.
    /// The values follow candle's dequantization formulas; [`Int8Weight::reproduces`] checks them.
    pub fn from_gguf(dtype: GgmlDType, data: &[u8], n: usize, k: usize) -> Option<Self> {
        let total = n * k;
        let (block, with_offset) = match dtype {
            GgmlDType::Q8_0 | GgmlDType::Q5_0 => (32, false),
            GgmlDType::Q4K => (32, true),
            GgmlDType::Q6K => (16, false),
            _ => return None,
        };
        let super_len = match dtype {
            GgmlDType::Q8_0 | GgmlDType::Q5_0 => 32,
            _ => 256,
        };
        if k % super_len != 0 || data.len() != total / super_len * dtype.type_size() {
            return None;
        }
        let mut q = vec![0i8; total];
        let mut scale = vec![0f32; total / block];
        let mut offset = with_offset.then(|| vec![0f32; total / block]);
        let bs = dtype.type_size();
        for (bi, b) in data.chunks_exact(bs).enumerate() {
            let base = bi * super_len;
            let (qs, sc) = (&mut q[base..base + super_len], base / block);
            match dtype {
                GgmlDType::Q8_0 => {
                    scale[sc] = f16_at(b, 0);
                    for (j, v) in qs.iter_mut().enumerate() {
                        *v = b[2 + j] as i8;
                    }
                }
                GgmlDType::Q5_0 => {
                    scale[sc] = f16_at(b, 0);
                    let qh = u32::from_le_bytes([b[2], b[3], b[4], b[5]]);
                    for j in 0..16 {
                        let xh0 = (((qh >> j) << 4) & 0x10) as u8;
                        let xh1 = ((qh >> (j + 12)) & 0x10) as u8;
                        qs[j] = (((b[6 + j] & 0x0F) | xh0) as i32 - 16) as i8;
                        qs[j + 16] = (((b[6 + j] >> 4) | xh1) as i32 - 16) as i8;
                    }
                }
                GgmlDType::Q4K => {
                    let (d, dmin) = (f16_at(b, 0), f16_at(b, 2));
                    let scales = &b[4..16];
                    let qb = &b[16..144];
                    let scale_min = |j: usize| -> (u8, u8) {
                        if j < 4 {
                            (scales[j] & 63, scales[j + 4] & 63)
                        } else {
                            (
                                (scales[j + 4] & 0xF) | ((scales[j - 4] >> 6) << 4),
                                (scales[j + 4] >> 4) | ((scales[j] >> 6) << 4),
                            )
                        }
                    };
                    let off = offset.as_mut().expect("Q4_K has offsets");
                    for (g, j) in (0..256).step_by(64).enumerate() {
                        let qq = &qb[j / 2..j / 2 + 32];
                        for half in 0..2 {
                            let (s, m) = scale_min(2 * g + half);
                            let sub = sc + 2 * g + half;
                            scale[sub] = d * s as f32;
                            off[sub] = -(dmin * m as f32);
                            for (l, v) in qq.iter().enumerate() {
                                let nib = if half == 0 { v & 0xF } else { v >> 4 };
                                qs[j + 32 * half + l] = nib as i8;
                            }
                        }
                    }
                }
                GgmlDType::Q6K => {
                    let (ql, qh) = (&b[0..128], &b[128..192]);
                    let scs = &b[192..208];
                    let d = f16_at(b, 208);
                    for n128 in (0..256).step_by(128) {
                        let idx = n128 / 128;
                        let (ql, qh, scs) = (&ql[64 * idx..], &qh[32 * idx..], &scs[8 * idx..]);
                        for l in 0..32 {
                            let is = l / 16;
                            let vals = [
                                ((ql[l] & 0xF) | ((qh[l] & 3) << 4)) as i8 - 32,
                                ((ql[l + 32] & 0xF) | (((qh[l] >> 2) & 3) << 4)) as i8 - 32,
                                ((ql[l] >> 4) | (((qh[l] >> 4) & 3) << 4)) as i8 - 32,
                                ((ql[l + 32] >> 4) | (((qh[l] >> 6) & 3) << 4)) as i8 - 32,
                            ];
                            for (t, v) in vals.into_iter().enumerate() {
                                let pos = n128 + l + 32 * t;
                                qs[pos] = v;
                                scale[sc + pos / 16] = d * (scs[is + 2 * t] as i8) as f32;
                            }
                        }
                    }
                }
                _ => unreachable!(),
            }
        }
        Some(Int8Weight::new(n, k, block, q, scale, offset))
    }

    /// A weight (n, k) from its values `q` (row-major), one `scale` per `block` values, and optional
    /// per-block offsets: `w = fma(q, scale, offset)`.
    pub fn new(
        n: usize,
        k: usize,
        block: usize,
        q: Vec<i8>,
        scale: Vec<f32>,
        offset: Option<Vec<f32>>,
    ) -> Self {
        assert!(
            block > 0 && k % block == 0,
            "k {k} is not a multiple of block {block}"
        );
        assert_eq!(q.len(), n * k, "q is not (n, k)");
        assert_eq!(scale.len(), n * k / block, "one scale per block");
        if let Some(o) = &offset {
            assert_eq!(o.len(), scale.len(), "one offset per block");
        }
        Int8Weight {
            n,
            k,
            block,
            q,
            scale,
            offset,
            int8_terms: std::sync::OnceLock::new(),
        }
    }

    /// Whether `fma(q, scale, offset)` equals every value of the row-major f32 weight `w`.
    pub fn reproduces(&self, w: &[f32]) -> bool {
        w.len() == self.n * self.k && w.iter().enumerate().all(|(i, &v)| self.value(i) == v)
    }

    /// The dequantized weight at flat index `i` (row-major).
    pub fn value(&self, i: usize) -> f32 {
        let b = i / self.block;
        let off = self.offset.as_ref().map(|o| o[b]).unwrap_or(0.0);
        (self.q[i] as f32).mul_add(self.scale[b], off)
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.q.len() + 4 * self.scale.len() + self.offset.as_ref().map_or(0, |o| 4 * o.len())
    }
}

/// Runs `run(first output row, its slice of yt)` over the output rows of `w` (the output-major
/// `yt` (n, m)), split across the rayon threads in whole rows (one task for small weights).
fn split_output_rows(
    yt: &mut [f32],
    m: usize,
    w: &Int8Weight,
    run: impl Fn(usize, &mut [f32]) + Sync,
) {
    let (n, k) = (w.n, w.k);
    let threads = candle_core::utils::get_num_threads().max(1);
    let rows_per_task = if threads == 1 || n * k < 1 << 16 {
        n
    } else {
        n.div_ceil(threads)
    };
    if rows_per_task >= n {
        run(0, yt);
    } else {
        yt.par_chunks_mut(rows_per_task * m)
            .enumerate()
            .for_each(|(i, out)| run(i * rows_per_task, out));
    }
}

/// `y = x w^T` for row-major f32 `x` (m, k) and an [`Int8Weight`] (n, k); returns `y` (m, n).
pub fn matmul_t_int8(x: &[f32], m: usize, w: &Int8Weight) -> Vec<f32> {
    let (n, k) = (w.n, w.k);
    assert_eq!(x.len(), m * k, "x is not (m, k)");
    let mut yt = vec![0f32; n * m];
    if m == 0 || n == 0 {
        return yt;
    }
    let bpr = k / w.block;
    split_output_rows(&mut yt, m, w, |o0, out| {
        let rows = out.len() / m;
        let q = &w.q[o0 * k..(o0 + rows) * k];
        let sc = &w.scale[o0 * bpr..(o0 + rows) * bpr];
        let off = w.offset.as_ref().map(|o| &o[o0 * bpr..(o0 + rows) * bpr]);
        int8_kernel(x, m, k, w.block, q, sc, off, out);
    });
    untranspose(&yt, m, n)
}

#[allow(clippy::too_many_arguments)]
fn int8_kernel(
    x: &[f32],
    m: usize,
    k: usize,
    block: usize,
    q: &[i8],
    sc: &[f32],
    off: Option<&[f32]>,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { avx2::int8_kernel(x, m, k, block, q, sc, off, out) };
            return;
        }
    }
    let bpr = k / block;
    let mut row = vec![0f32; k];
    for o in 0..out.len() / m {
        for (i, v) in row.iter_mut().enumerate() {
            let b = o * bpr + i / block;
            *v = (q[o * k + i] as f32).mul_add(sc[b], off.map_or(0.0, |f| f[b]));
        }
        for r in 0..m {
            out[o * m + r] = x[r * k..(r + 1) * k]
                .iter()
                .zip(&row)
                .map(|(a, b)| a * b)
                .sum();
        }
    }
}

fn pick_kernel() -> Kernel {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            return avx2::kernel;
        }
    }
    scalar_kernel
}

/// `out[o * m + r] = x[r] . w[o]` for every weight row `o` of `w`.
fn scalar_kernel(x: &[f32], m: usize, k: usize, w: &[f32], out: &mut [f32]) {
    for (o, wr) in w.chunks_exact(k).enumerate() {
        for r in 0..m {
            let xr = &x[r * k..(r + 1) * k];
            out[o * m + r] = xr.iter().zip(wr).map(|(a, b)| a * b).sum();
        }
    }
}

/// `gelu_pytorch_tanh` of every value, in place: `0.5 x (1 + tanh(c (x + 0.044715 x^3)))` with
/// `1 + tanh(u) = 2 e / (e + 1)`, `e = exp(2u)`, and a vectorised `exp` (Cephes' polynomial, relative error
/// below 2e-7), so the result equals candle's scalar GELU to about 1e-6 relative. Long inputs (a
/// training batch) are split across the rayon threads.
pub fn gelu_tanh_in_place(v: &mut [f32]) {
    const PAR: usize = 1 << 16;
    if v.len() > PAR && candle_core::utils::get_num_threads() > 1 {
        v.par_chunks_mut(PAR / 4).for_each(gelu_chunk);
    } else {
        gelu_chunk(v);
    }
}

/// The gradient of [`gelu_tanh_in_place`]'s function: `g * gelu'(x)` elementwise, with
/// `gelu'(x) = (1 + t) / 2 + x (1 - t^2) c (1 + 3 a x^2) / 2`, `t = tanh(c (x + a x^3))`. Vectorised
/// like the forward pass (`1 + t = 2 e / (e + 1)`, `1 - t = 2 / (e + 1)`, `e = exp(2u)`); long inputs
/// are split across the rayon threads.
pub fn gelu_tanh_grad(x: &[f32], g: &[f32]) -> Vec<f32> {
    assert_eq!(
        x.len(),
        g.len(),
        "gelu_tanh_grad: input and gradient lengths"
    );
    const PAR: usize = 1 << 16;
    let mut out = g.to_vec();
    if x.len() > PAR && candle_core::utils::get_num_threads() > 1 {
        out.par_chunks_mut(PAR / 4)
            .zip(x.par_chunks(PAR / 4))
            .for_each(|(o, x)| gelu_grad_chunk(x, o));
    } else {
        gelu_grad_chunk(x, &mut out);
    }
    out
}

/// `g *= gelu'(x)` over one chunk.
fn gelu_grad_chunk(x: &[f32], g: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { avx2::gelu_grad(x, g) };
            return;
        }
    }
    gelu_grad_scalar(x, g);
}

fn gelu_grad_scalar(x: &[f32], g: &mut [f32]) {
    let c = (2.0f32 / std::f32::consts::PI).sqrt();
    for (&x, g) in x.iter().zip(g) {
        let x2 = x * x;
        let t = (c * x * (1.0 + 0.044715 * x2)).tanh();
        let d = 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * x2);
        *g *= d;
    }
}

/// Replaces a row of logits by `exp(l - max)` and returns `(max, sum of the exps)`: the pieces of
/// a log-sum-exp and a softmax, in two vectorised sweeps (max, then exp and sum).
pub fn exp_shifted_in_place(v: &mut [f32]) -> (f32, f32) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected at run time.
            return unsafe { avx2::exp_shifted(v) };
        }
    }
    let max = v.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let mut sum = 0f32;
    for e in v.iter_mut() {
        *e = (*e - max).exp();
        sum += *e;
    }
    (max, sum)
}

fn gelu_chunk(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { avx2::gelu(v) };
            return;
        }
    }
    gelu_scalar(v);
}

fn gelu_scalar(v: &mut [f32]) {
    let c = (2.0f32 / std::f32::consts::PI).sqrt();
    for x in v {
        *x = 0.5 * *x * (1.0 + (c * *x * (1.0 + 0.044715 * *x * *x)).tanh());
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// `exp` of 8 lanes: Cephes' range reduction (`x = n ln2 + r`) and degree-5 polynomial.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn exp8(x: __m256) -> __m256 {
        let x = _mm256_min_ps(
            _mm256_max_ps(x, _mm256_set1_ps(-87.3)),
            _mm256_set1_ps(88.3),
        );
        let n = _mm256_round_ps(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
        );
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
        let mut p = _mm256_set1_ps(1.987_569_1e-4);
        for c in [
            1.398_199_9e-3,
            8.333_452e-3,
            4.166_579_6e-2,
            0.166_666_65,
            0.5,
        ] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let r2 = _mm256_mul_ps(r, r);
        let y = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
        let pow2 = _mm256_slli_epi32(
            _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)),
            23,
        );
        _mm256_mul_ps(y, _mm256_castsi256_ps(pow2))
    }

    /// [`super::exp_shifted_in_place`] on 8 lanes at a time.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn exp_shifted(v: &mut [f32]) -> (f32, f32) {
        let body = v.len() / 8 * 8;
        let p = v.as_mut_ptr();
        let mut m = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut i = 0;
        while i < body {
            m = _mm256_max_ps(m, _mm256_loadu_ps(p.add(i)));
            i += 8;
        }
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), m);
        let max = lanes
            .iter()
            .chain(&v[body..])
            .fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let mx = _mm256_set1_ps(max);
        let mut acc = _mm256_setzero_ps();
        i = 0;
        while i < body {
            let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(p.add(i)), mx));
            _mm256_storeu_ps(p.add(i), e);
            acc = _mm256_add_ps(acc, e);
            i += 8;
        }
        let mut sum = hsum(acc);
        for e in &mut v[body..] {
            *e = (*e - max).exp();
            sum += *e;
        }
        (max, sum)
    }

    /// [`super::gelu_tanh_in_place`] on 8 lanes at a time; the tail by the scalar formula.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn gelu(v: &mut [f32]) {
        let c = _mm256_set1_ps((2.0f32 / std::f32::consts::PI).sqrt());
        let (a, half, one, two) = (
            _mm256_set1_ps(0.044715),
            _mm256_set1_ps(0.5),
            _mm256_set1_ps(1.0),
            _mm256_set1_ps(2.0),
        );
        let body = v.len() / 8 * 8;
        let p = v.as_mut_ptr();
        let mut i = 0;
        while i < body {
            let x = _mm256_loadu_ps(p.add(i));
            let x2 = _mm256_mul_ps(x, x);
            let u = _mm256_mul_ps(_mm256_mul_ps(c, x), _mm256_fmadd_ps(a, x2, one));
            let e = exp8(_mm256_mul_ps(two, u));
            // 1 + tanh(u) = 2 e / (e + 1) with e = exp(2u): no cancellation where tanh(u) is
            // near -1 (e / (e + 1) also stays finite at the clamp)
            let one_plus_t = _mm256_mul_ps(two, _mm256_div_ps(e, _mm256_add_ps(e, one)));
            _mm256_storeu_ps(p.add(i), _mm256_mul_ps(_mm256_mul_ps(half, x), one_plus_t));
            i += 8;
        }
        super::gelu_scalar(&mut v[body..]);
    }

    /// [`super::gelu_tanh_grad`] on 8 lanes at a time; the tail by the scalar formula.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn gelu_grad(x: &[f32], g: &mut [f32]) {
        let c = _mm256_set1_ps((2.0f32 / std::f32::consts::PI).sqrt());
        let (a, a3, half, one, two) = (
            _mm256_set1_ps(0.044715),
            _mm256_set1_ps(3.0 * 0.044715),
            _mm256_set1_ps(0.5),
            _mm256_set1_ps(1.0),
            _mm256_set1_ps(2.0),
        );
        let n = x.len().min(g.len());
        let body = n / 8 * 8;
        let (xp, gp) = (x.as_ptr(), g.as_mut_ptr());
        let mut i = 0;
        while i < body {
            let x = _mm256_loadu_ps(xp.add(i));
            let x2 = _mm256_mul_ps(x, x);
            let u = _mm256_mul_ps(_mm256_mul_ps(c, x), _mm256_fmadd_ps(a, x2, one));
            let e = exp8(_mm256_mul_ps(two, u));
            let r = _mm256_div_ps(two, _mm256_add_ps(e, one));
            // 1 + t = e r, 1 - t = r (r = 2 / (e + 1)), so 1 - t^2 = e r^2
            let one_plus_t = _mm256_mul_ps(e, r);
            let one_minus_t2 = _mm256_mul_ps(one_plus_t, r);
            let du = _mm256_mul_ps(c, _mm256_fmadd_ps(a3, x2, one));
            let right = _mm256_mul_ps(_mm256_mul_ps(x, one_minus_t2), du);
            let d = _mm256_mul_ps(half, _mm256_add_ps(one_plus_t, right));
            _mm256_storeu_ps(gp.add(i), _mm256_mul_ps(_mm256_loadu_ps(gp.add(i)), d));
            i += 8;
        }
        super::gelu_grad_scalar(&x[body..n], &mut g[body..n]);
    }

    pub fn kernel(x: &[f32], m: usize, k: usize, w: &[f32], out: &mut [f32]) {
        // SAFETY: only selected after runtime detection of AVX2 and FMA; every load stays within
        // the slices (checked by the loop bounds in `rows`).
        unsafe { kernel_avx2(x, m, k, w, out) }
    }

    /// Few-row kernel over int8 weights: one or two input rows widen each block of 8 weights in
    /// registers (`fma(q, scale, offset)`, exact) and multiply it at once; more rows go to
    /// [`int8_pairs`].
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn int8_kernel(
        x: &[f32],
        m: usize,
        k: usize,
        block: usize,
        q: &[i8],
        sc: &[f32],
        off: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let bpr = k / block;
        let n = out.len() / m;
        assert!(q.len() >= n * k && sc.len() >= n * bpr && x.len() >= m * k);
        if m > 2 {
            return int8_pairs(x, m, k, block, q, sc, off, out);
        }
        for o in 0..n {
            let dst = &mut out[o * m..(o + 1) * m];
            if m == 1 {
                int8_rows::<1>(x, 0, k, block, q, sc, off, o, dst);
            } else {
                int8_rows::<2>(x, 0, k, block, q, sc, off, o, dst);
            }
        }
    }

    /// The int8 kernel for more than two input rows: two weight rows at a time are widened to f32
    /// once (into L1-resident buffers), then every group of up to 5 input rows is multiplied with
    /// both, so that each input load feeds two FMAs and each weight is widened once however many
    /// rows there are. Five rows keep their 10 accumulators, the two weight vectors and the input
    /// vector in the 16 ymm registers.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn int8_pairs(
        x: &[f32],
        m: usize,
        k: usize,
        block: usize,
        q: &[i8],
        sc: &[f32],
        off: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let n = out.len() / m;
        let mut wa = vec![0f32; k];
        let mut wb = vec![0f32; k];
        let mut o = 0;
        while o < n {
            let pair = o + 1 < n;
            widen_row(k, block, q, sc, off, o, &mut wa);
            if pair {
                widen_row(k, block, q, sc, off, o + 1, &mut wb);
            } else {
                wb.copy_from_slice(&wa);
            }
            let mut r = 0;
            while r < m {
                let take = (m - r).min(5);
                let (da, db) = out[o * m..].split_at_mut(m);
                let db = if pair { &mut db[..m] } else { &mut [][..] };
                macro_rules! go {
                    ($($r:literal)*) => {
                        match take {
                            $($r => pair_rows::<$r>(x, r, k, &wa, &wb, da, db),)*
                            _ => unreachable!(),
                        }
                    };
                }
                go!(1 2 3 4 5);
                r += take;
            }
            o += 2;
        }
    }

    /// Weight row `o` as f32: `fma(q, scale, offset)` per value (exact, as in [`super::Int8Weight`]).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn widen_row(
        k: usize,
        block: usize,
        q: &[i8],
        sc: &[f32],
        off: Option<&[f32]>,
        o: usize,
        dst: &mut [f32],
    ) {
        let bpr = k / block;
        let qp = q.as_ptr().add(o * k);
        let dp = dst.as_mut_ptr();
        for b in 0..bpr {
            let s = _mm256_set1_ps(*sc.get_unchecked(o * bpr + b));
            let f = _mm256_set1_ps(off.map_or(0.0, |f| *f.get_unchecked(o * bpr + b)));
            let mut i = b * block;
            let end = i + block;
            while i < end {
                let qv = _mm_loadl_epi64(qp.add(i) as *const __m128i);
                let w = _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(qv)), s, f);
                _mm256_storeu_ps(dp.add(i), w);
                i += 8;
            }
        }
    }

    /// Dot products of input rows `r0..r0 + R` with the widened weight rows `wa` and `wb` (`db`
    /// empty: `wb` is padding and only `da` is written).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn pair_rows<const R: usize>(
        x: &[f32],
        r0: usize,
        k: usize,
        wa: &[f32],
        wb: &[f32],
        da: &mut [f32],
        db: &mut [f32],
    ) {
        debug_assert!(x.len() >= (r0 + R) * k && wa.len() == k && wb.len() == k && k % 8 == 0);
        let xp = x.as_ptr().add(r0 * k);
        let (ap, bp) = (wa.as_ptr(), wb.as_ptr());
        let mut acc_a = [_mm256_setzero_ps(); R];
        let mut acc_b = [_mm256_setzero_ps(); R];
        let mut i = 0;
        while i < k {
            let a = _mm256_loadu_ps(ap.add(i));
            let b = _mm256_loadu_ps(bp.add(i));
            for j in 0..R {
                let xv = _mm256_loadu_ps(xp.add(j * k + i));
                acc_a[j] = _mm256_fmadd_ps(xv, a, acc_a[j]);
                acc_b[j] = _mm256_fmadd_ps(xv, b, acc_b[j]);
            }
            i += 8;
        }
        for j in 0..R {
            da[r0 + j] = hsum(acc_a[j]);
            if !db.is_empty() {
                db[r0 + j] = hsum(acc_b[j]);
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_hadd_ps(s, s);
        let s = _mm_hadd_ps(s, s);
        _mm_cvtss_f32(s)
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn int8_rows<const R: usize>(
        x: &[f32],
        r0: usize,
        k: usize,
        block: usize,
        q: &[i8],
        sc: &[f32],
        off: Option<&[f32]>,
        o: usize,
        dst: &mut [f32],
    ) {
        let bpr = k / block;
        let xp = x.as_ptr().add(r0 * k);
        let qp = q.as_ptr().add(o * k);
        // two accumulators per row: independent FMA chains for the even and odd groups of 8
        let mut a0 = [_mm256_setzero_ps(); R];
        let mut a1 = [_mm256_setzero_ps(); R];
        for b in 0..bpr {
            let s = _mm256_set1_ps(*sc.get_unchecked(o * bpr + b));
            let f = _mm256_set1_ps(off.map_or(0.0, |f| *f.get_unchecked(o * bpr + b)));
            let mut i = b * block;
            let end = i + block;
            while i < end {
                let q0 = _mm_loadl_epi64(qp.add(i) as *const __m128i);
                let q1 = _mm_loadl_epi64(qp.add(i + 8) as *const __m128i);
                let w0 = _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(q0)), s, f);
                let w1 = _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(q1)), s, f);
                for j in 0..R {
                    let xj = xp.add(j * k + i);
                    a0[j] = _mm256_fmadd_ps(_mm256_loadu_ps(xj), w0, a0[j]);
                    a1[j] = _mm256_fmadd_ps(_mm256_loadu_ps(xj.add(8)), w1, a1[j]);
                }
                i += 16;
            }
        }
        for j in 0..R {
            let v = _mm256_add_ps(a0[j], a1[j]);
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
            let s = _mm_hadd_ps(s, s);
            let s = _mm_hadd_ps(s, s);
            dst[r0 + j] = _mm_cvtss_f32(s);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn kernel_avx2(x: &[f32], m: usize, k: usize, w: &[f32], out: &mut [f32]) {
        for (o, wr) in w.chunks_exact(k).enumerate() {
            let dst = &mut out[o * m..(o + 1) * m];
            let mut r = 0;
            while r < m {
                match m - r {
                    1 => {
                        rows::<1>(x, r, k, wr, dst);
                        r += 1
                    }
                    2 => {
                        rows::<2>(x, r, k, wr, dst);
                        r += 2
                    }
                    3 => {
                        rows::<3>(x, r, k, wr, dst);
                        r += 3
                    }
                    _ => {
                        rows::<4>(x, r, k, wr, dst);
                        r += 4
                    }
                }
            }
        }
    }

    /// Dot products of input rows `r0..r0 + R` with one weight row, two accumulators per row.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn rows<const R: usize>(x: &[f32], r0: usize, k: usize, wr: &[f32], dst: &mut [f32]) {
        debug_assert!(x.len() >= (r0 + R) * k && wr.len() == k);
        let xp = x.as_ptr().add(r0 * k);
        let wp = wr.as_ptr();
        let mut a0 = [_mm256_setzero_ps(); R];
        let mut a1 = [_mm256_setzero_ps(); R];
        let k16 = k / 16 * 16;
        let mut i = 0;
        while i < k16 {
            let w0 = _mm256_loadu_ps(wp.add(i));
            let w1 = _mm256_loadu_ps(wp.add(i + 8));
            for j in 0..R {
                let xj = xp.add(j * k + i);
                a0[j] = _mm256_fmadd_ps(_mm256_loadu_ps(xj), w0, a0[j]);
                a1[j] = _mm256_fmadd_ps(_mm256_loadu_ps(xj.add(8)), w1, a1[j]);
            }
            i += 16;
        }
        for j in 0..R {
            let v = _mm256_add_ps(a0[j], a1[j]);
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
            let s = _mm_hadd_ps(s, s);
            let s = _mm_hadd_ps(s, s);
            let mut total = _mm_cvtss_f32(s);
            for t in k16..k {
                total += *xp.add(j * k + t) * *wp.add(t);
            }
            dst[r0 + j] = total;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_weights_reproduce_candle_dequantization_exactly() {
        use candle_core::quantized::QTensor;
        use candle_core::{Device, Tensor};
        let (n, k) = (5, 512);
        let vals: Vec<f32> = (0..n * k)
            .map(|i| ((i as f32) * 0.37).sin() * (1.0 + (i % 7) as f32))
            .collect();
        let t = Tensor::from_vec(vals, (n, k), &Device::Cpu).unwrap();
        let x: Vec<f32> = (0..23 * k).map(|i| ((i as f32) * 0.11).cos()).collect();
        for dt in [
            GgmlDType::Q8_0,
            GgmlDType::Q5_0,
            GgmlDType::Q4K,
            GgmlDType::Q6K,
        ] {
            let qt = QTensor::quantize(&t, dt).unwrap();
            let deq: Vec<f32> = qt
                .dequantize(&Device::Cpu)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let data = qt.data().unwrap();
            let w = Int8Weight::from_gguf(dt, &data, n, k).expect("decodable");
            assert!(w.reproduces(&deq), "{dt:?}");
            // one and two rows (weights widened in registers), then the paired-row path with
            // full and partial groups of rows and an odd number of weight rows
            for m in [1, 2, 3, 7, 23] {
                let y = matmul_t_int8(&x[..m * k], m, &w);
                let r = matmul_t_small(&x[..m * k], m, k, &deq, n);
                for (a, b) in y.iter().zip(&r) {
                    assert!(
                        (a - b).abs() < 1e-4 * (1.0 + b.abs()),
                        "{dt:?} m {m}: {a} vs {b}"
                    );
                }
            }
        }
        assert!(Int8Weight::from_gguf(GgmlDType::Q4_1, &[], 1, 32).is_none());
    }

    fn reference(x: &[f32], m: usize, k: usize, w: &[f32], n: usize) -> Vec<f64> {
        let mut y = vec![0f64; m * n];
        for r in 0..m {
            for o in 0..n {
                y[r * n + o] = (0..k)
                    .map(|i| x[r * k + i] as f64 * w[o * k + i] as f64)
                    .sum();
            }
        }
        y
    }

    #[test]
    fn small_matmul_matches_a_reference_for_odd_shapes() {
        let mut s = 1u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
        };
        for &(m, k, n) in &[
            (1, 7, 3),
            (5, 640, 33),
            (4, 16, 5),
            (7, 100, 300),
            (16, 37, 1),
        ] {
            let x: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
            let w: Vec<f32> = (0..n * k).map(|_| rnd()).collect();
            let y = matmul_t_small(&x, m, k, &w, n);
            let r = reference(&x, m, k, &w, n);
            for (a, b) in y.iter().zip(&r) {
                assert!(
                    (*a as f64 - b).abs() < 1e-5 * (1.0 + b.abs()),
                    "{m}x{k}x{n}: {a} vs {b}"
                );
            }
            let mut ys = vec![0f32; n * m];
            scalar_kernel(&x, m, k, &w, &mut ys);
            for o in 0..n {
                for row in 0..m {
                    let b = r[row * n + o];
                    assert!((ys[o * m + row] as f64 - b).abs() < 1e-5 * (1.0 + b.abs()));
                }
            }
        }
    }
}

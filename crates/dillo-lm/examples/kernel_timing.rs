//! Time of the few-row int8 kernel against f32 gemm, by the number of input rows, on the shapes of
//! the 270M backbone's projections (`cargo run --release -p dillo-lm --example kernel_timing`).
//! A benchmark, not a test: it prints what it measured and asserts nothing.
use std::time::Instant;

use candle_core::{Device, Tensor};
use dillo_lm::kernels::{matmul_t_int8, matmul_t_q8, Int8Weight, INT8_ROWS, SMALL_ROWS};

fn best_us(reps: usize, mut f: impl FnMut()) -> f64 {
    (0..5)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                f();
            }
            t.elapsed().as_secs_f64() * 1e6 / reps as f64
        })
        .fold(f64::MAX, f64::min)
}

fn main() {
    println!(
        "threads {} (candle), the f32 kernel used up to {SMALL_ROWS} rows, the int8 kernel up to {INT8_ROWS}; best of 5 x 50 calls",
        candle_core::utils::get_num_threads()
    );
    for (n, k) in [(2048usize, 640usize), (640, 2048)] {
        let w = Int8Weight::new(
            n,
            k,
            32,
            (0..n * k).map(|i| (i % 13) as i8 - 6).collect(),
            vec![0.01; n * k / 32],
            None,
        );
        let wf: Vec<f32> = (0..n * k).map(|i| w.value(i)).collect();
        let wt = Tensor::from_vec(wf, (n, k), &Device::Cpu).unwrap();
        for m in [1usize, 2, 4, 5, 8, 12, 16, 20, 32, 48, 64] {
            let x: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
            let xt = Tensor::from_vec(x.clone(), (m, k), &Device::Cpu).unwrap();
            let int8 = best_us(50, || {
                std::hint::black_box(matmul_t_int8(&x, m, &w));
            });
            let q8 = best_us(50, || {
                std::hint::black_box(matmul_t_q8(&x, m, &w));
            });
            let gemm = best_us(50, || {
                std::hint::black_box(xt.matmul(&wt.t().unwrap()).unwrap());
            });
            println!(
                "W {n} x {k}, {m:2} rows: int8 kernel {int8:6.0} us, int8 inputs {q8:6.0} us, f32 gemm {gemm:6.0} us"
            );
        }
    }
    // The backbone's weights do not fit any cache: a pass streams them from memory. The same
    // kernel over 64 distinct matrices (~90 MB of int8) shows what one decision pass costs.
    let mats: Vec<Int8Weight> = (0..64)
        .map(|s| {
            Int8Weight::new(
                2048,
                640,
                32,
                (0..2048 * 640).map(|i| ((i + s) % 13) as i8 - 6).collect(),
                vec![0.01; 2048 * 640 / 32],
                None,
            )
        })
        .collect();
    let bytes: usize = mats.iter().map(|w| w.bytes()).sum();
    for m in [1usize, 5, 10, 20] {
        let x: Vec<f32> = (0..m * 640).map(|i| (i % 7) as f32 * 0.1).collect();
        let t = best_us(3, || {
            for w in &mats {
                std::hint::black_box(matmul_t_int8(&x, m, w));
            }
        });
        let tq = best_us(3, || {
            for w in &mats {
                std::hint::black_box(matmul_t_q8(&x, m, w));
            }
        });
        println!(
            "64 matrices 2048 x 640 from memory ({:.0} MB), {m:2} rows: {:.0} us per matrix ({:.1} GB/s), int8 inputs {:.0} us ({:.1} GB/s)",
            bytes as f64 / 1e6,
            t / 64.0,
            bytes as f64 / t / 1e3,
            tq / 64.0,
            bytes as f64 / tq / 1e3
        );
    }
}

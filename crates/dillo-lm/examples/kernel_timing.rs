//! Time of the few-row int8 kernel against f32 gemm, by the number of input rows, on the shapes of
//! the 270M backbone's projections (`cargo run --release -p dillo-lm --example kernel_timing`).
//! A benchmark, not a test: it prints what it measured and asserts nothing.
use std::time::Instant;

use candle_core::{Device, Tensor};
use dillo_lm::kernels::{matmul_t_int8, Int8Weight, SMALL_ROWS};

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
        "threads {} (candle), kernel used up to {SMALL_ROWS} rows; best of 5 x 50 calls",
        candle_core::utils::get_num_threads()
    );
    for (n, k) in [(2048usize, 640usize), (640, 2048)] {
        let w = Int8Weight {
            n,
            k,
            block: 32,
            q: (0..n * k).map(|i| (i % 13) as i8 - 6).collect(),
            scale: vec![0.01; n * k / 32],
            offset: None,
        };
        let wf: Vec<f32> = (0..n * k).map(|i| w.value(i)).collect();
        let wt = Tensor::from_vec(wf, (n, k), &Device::Cpu).unwrap();
        for m in [1usize, 2, 4, 5, 8, 12, 16, 20, 32] {
            let x: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
            let xt = Tensor::from_vec(x.clone(), (m, k), &Device::Cpu).unwrap();
            let int8 = best_us(50, || {
                std::hint::black_box(matmul_t_int8(&x, m, &w));
            });
            let gemm = best_us(50, || {
                std::hint::black_box(xt.matmul(&wt.t().unwrap()).unwrap());
            });
            println!("W {n} x {k}, {m:2} rows: int8 kernel {int8:6.0} us, f32 gemm {gemm:6.0} us");
        }
    }
}

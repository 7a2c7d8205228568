//! The portable fallback: the `gemm` crate (run-time dispatched AVX2/FMA,
//! NEON or scalar kernels; it builds on every target) on row-major weights.
//!
//! The output is cut into a fixed grid of `CHUNK x CHUNK` blocks that does
//! not depend on the thread count, and each block is one single-threaded
//! `gemm` call; the pool's threads take whole blocks. So every element sees
//! exactly the same call, and results are identical for every thread count.
//!
//! Each block is computed into a per-thread scratch tile and then finished
//! by the shared epilogue (`acc + b`, then GELU or the residual add), the
//! same operations every other kernel does.

use crate::activation::epilogue_row;
use crate::bf16::round_to_bf16;
use crate::kind::Epilogue;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::pool::wait_until;
use crate::pool::Pool;
use crate::util::{div_ceil, SendPtr};

const CHUNK: usize = 256;

/// `out = epi(x @ w + bias)` with `w` row-major `[k, n]` and `bias` `n`
/// values; `round` rounds the activations to bf16 first (into the pool's
/// scratch).
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward(
    w: &[f32],
    bias: &[f32],
    k: usize,
    n: usize,
    x: &[f32],
    m: usize,
    out: &mut [f32],
    pool: &Pool,
    round: bool,
    epi: Epilogue,
) {
    let mut scratch = pool.lock_scratch();
    let tile = CHUNK.min(m) * CHUNK.min(n);
    let tmp = SendPtr::new(scratch.c.ensure(pool.threads() * tile * 4) as *mut f32);
    let slots = AtomicUsize::new(0);
    let lhs = if round {
        SendPtr::new(scratch.a.ensure(m * k * 4) as *mut f32)
    } else {
        SendPtr::from_const(x.as_ptr())
    };
    let xs = SendPtr::from_const(x.as_ptr());
    let wp = SendPtr::from_const(w.as_ptr());
    let outp = SendPtr::new(out.as_mut_ptr());
    let biasp = SendPtr::from_const(bias.as_ptr());
    let row_chunks = div_ceil(m, CHUNK);
    let col_chunks = div_ceil(n, CHUNK);
    let units = row_chunks * col_chunks;
    let next_row = AtomicUsize::new(0);
    let rounded_rows = AtomicUsize::new(0);
    let next_unit = AtomicUsize::new(0);
    pool.run_job(&|| {
        if round {
            loop {
                let row = next_row.fetch_add(1, Ordering::Relaxed);
                if row >= m {
                    break;
                }
                // SAFETY: each row is taken by one thread; sizes checked by
                // the caller.
                unsafe {
                    let src = std::slice::from_raw_parts(xs.get().add(row * k), k);
                    let dst = std::slice::from_raw_parts_mut(lhs.get().add(row * k), k);
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d = round_to_bf16(s);
                    }
                }
                rounded_rows.fetch_add(1, Ordering::Release);
            }
            wait_until(|| rounded_rows.load(Ordering::Acquire) == m);
        }
        // SAFETY: each joining thread gets its own tile (a thread joins a
        // job at most once, so the slot is < threads).
        let tmp = unsafe { tmp.get().add(slots.fetch_add(1, Ordering::Relaxed) * tile) };
        loop {
            let unit = next_unit.fetch_add(1, Ordering::Relaxed);
            if unit >= units {
                break;
            }
            let r0 = (unit / col_chunks) * CHUNK;
            let c0 = (unit % col_chunks) * CHUNK;
            let rows = CHUNK.min(m - r0);
            let cols = CHUNK.min(n - c0);
            // SAFETY: output blocks are disjoint per unit; all pointers stay
            // inside x (m*k), w (k*n), out (m*n), bias (n) and this
            // thread's tile (rows*cols <= tile).
            unsafe {
                gemm::gemm(
                    rows,
                    cols,
                    k,
                    tmp,
                    1,
                    cols as isize,
                    false,
                    lhs.get().add(r0 * k),
                    1,
                    k as isize,
                    wp.get().add(c0),
                    1,
                    n as isize,
                    0.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
                let b = std::slice::from_raw_parts(biasp.get().add(c0), cols);
                for r in 0..rows {
                    let acc = std::slice::from_raw_parts(tmp.add(r * cols), cols);
                    let d = std::slice::from_raw_parts_mut(outp.get().add((r0 + r) * n + c0), cols);
                    epilogue_row(d, acc, b, epi);
                }
            }
        }
    });
}

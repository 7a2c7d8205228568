//! The worker pool's contract and the bf16 rounding against the `half` crate.

use std::sync::atomic::{AtomicUsize, Ordering};

use mgdt_kernels::{bf16_bits_to_f32, f32_to_bf16_bits, KernelError, Pool};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn every_part_runs_once_per_job() {
    for threads in 1..=3 {
        let pool = Pool::new(threads).unwrap();
        assert_eq!(pool.threads(), threads);
        for job in 0..300 {
            let parts = job % 7; // 0 parts, fewer and more parts than threads
            let hits: Vec<AtomicUsize> = (0..parts).map(|_| AtomicUsize::new(0)).collect();
            pool.run(parts, |part| {
                hits[part].fetch_add(1, Ordering::Relaxed);
            });
            assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
        }
    }
}

#[test]
fn workers_take_part_in_jobs() {
    // Parts that take a while give the worker time to wake and join.
    let pool = Pool::new(2).unwrap();
    let ids = std::sync::Mutex::new(std::collections::HashSet::new());
    for _ in 0..20 {
        pool.run(8, |_| {
            std::thread::sleep(std::time::Duration::from_millis(2));
            ids.lock().unwrap().insert(std::thread::current().id());
        });
    }
    assert_eq!(
        ids.into_inner().unwrap().len(),
        2,
        "the worker never ran a part"
    );
}

#[test]
fn zero_threads_is_an_error() {
    assert!(matches!(Pool::new(0), Err(KernelError::ZeroThreads)));
    assert_eq!(
        Pool::new(0).unwrap_err().to_string(),
        "a kernel pool needs at least 1 thread, got 0"
    );
}

#[test]
fn a_worker_panic_reaches_the_caller_and_the_pool_survives() {
    let pool = Pool::new(2).unwrap();
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        pool.run(2, |part| {
            if part == 1 {
                panic!("boom in part 1");
            }
        })
    }));
    assert!(r.is_err());
    let n = AtomicUsize::new(0);
    pool.run(5, |_| {
        n.fetch_add(1, Ordering::Relaxed);
    });
    assert_eq!(n.into_inner(), 5);
}

#[test]
fn reentrant_use_panics_instead_of_deadlocking() {
    let pool = Pool::new(2).unwrap();
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        pool.run(1, |_| {
            pool.run(1, |_| {});
        })
    }));
    let msg = r.unwrap_err();
    let msg = msg
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| msg.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default();
    assert!(msg.contains("re-entrantly"), "unexpected panic: {msg}");
}

#[test]
fn concurrent_callers_are_serialised() {
    let pool = Pool::new(2).unwrap();
    let total = AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..3 {
            s.spawn(|| {
                for _ in 0..100 {
                    pool.run(2, |_| {
                        total.fetch_add(1, Ordering::Relaxed);
                    });
                }
            });
        }
    });
    assert_eq!(total.into_inner(), 3 * 100 * 2);
}

#[test]
fn bf16_rounding_matches_half_crate() {
    let check = |x: f32| {
        let ours = f32_to_bf16_bits(x);
        let theirs = half::bf16::from_f32(x);
        if x.is_nan() {
            assert!(
                bf16_bits_to_f32(ours).is_nan(),
                "NaN {:#x} lost",
                x.to_bits()
            );
        } else {
            assert_eq!(ours, theirs.to_bits(), "x = {x:e} ({:#010x})", x.to_bits());
            assert_eq!(bf16_bits_to_f32(ours), theirs.to_f32());
        }
    };
    // Every tie pattern, overflow to infinity, denormals, signed zeros.
    for &x in &[
        0.0f32,
        -0.0,
        1.0,
        f32::MAX,
        f32::MIN,
        f32::MIN_POSITIVE,
        1e-40,
        -1e-40,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        f32::from_bits(0x3f80_8000), // tie, even below: rounds down
        f32::from_bits(0x3f81_8000), // tie, odd below: rounds up
        f32::from_bits(0x3f80_8001),
        f32::from_bits(0x7f7f_8000), // tie at the top: overflows to inf
    ] {
        check(x);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    for _ in 0..1_000_000 {
        check(f32::from_bits(rng.random::<u32>()));
    }
}

#[test]
fn layers_and_pools_can_be_shared_across_threads() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<Pool>();
    send_sync::<mgdt_kernels::PackedLinear>();
}

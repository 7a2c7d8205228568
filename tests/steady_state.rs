//! A steady stream of agent steps on a packed backend does not allocate the
//! first pass's key-value cache anew: `Engine::decide` hands the previous
//! step's buffers back to the model (`mgdt_packed::PackedModel::recycle`)
//! and the next pass fills them.
//!
//! Measured with a counting global allocator (this file is its own test
//! binary, with one test, so nothing else allocates meanwhile). The model is
//! sized so that one window's key-value cache (8 blocks x keys and values x
//! 36 tokens x 512 values x 4 bytes = 1.18 MB) dwarfs everything else a
//! step allocates (frames, logits, decisions: tens of KB). Bound: a
//! steady-state step makes no allocation as large as one cache (without the
//! reuse it makes one per window, of exactly that size); the bytes it
//! allocates in all are printed.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use mtro_engine::mgdt::Config;
use mtro_engine::{AgentSpec, Engine, Frame, Observation, StrategyKind, StrategySpec};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static BYTES: AtomicUsize = AtomicUsize::new(0);
/// Allocations of at least this many bytes are counted in `BIG`.
static BIG_SIZE: AtomicUsize = AtomicUsize::new(usize::MAX);
static BIG: AtomicUsize = AtomicUsize::new(0);

fn count(size: usize) {
    if COUNTING.load(Ordering::Relaxed) {
        BYTES.fetch_add(size, Ordering::Relaxed);
        if size >= BIG_SIZE.load(Ordering::Relaxed) {
            BIG.fetch_add(1, Ordering::Relaxed);
        }
    }
}

// SAFETY: forwards to the system allocator; only counts on the side.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        System.alloc_zeroed(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size);
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

#[test]
fn steady_state_steps_reuse_the_key_value_cache() {
    let c = Config {
        num_layers: 8,
        num_heads: 8,
        ..Config::tiny()
    };
    let kv_bytes = c.num_layers * 2 * c.num_patches() * c.attn_size() * 4;
    assert_eq!(kv_bytes, 1_179_648);
    let engine = Engine::random(&c, 5).unwrap();
    let mut agent = engine
        .agent(AgentSpec::new("Breakout", StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(1))
        .unwrap();
    let frames: Vec<Vec<u8>> = (0..16)
        .map(|s| {
            (0..84 * 84)
                .map(|p| ((p * 7 + s * 13) % 256) as u8)
                .collect()
        })
        .collect();
    let mut step = |i: usize| {
        let obs = Observation {
            frame: Frame::Preprocessed(&frames[i % frames.len()]),
            reward: 0.0,
        };
        agent.step(obs).unwrap();
    };
    // Warm-up: the window fills, the workspace and the spare buffers settle.
    for i in 0..6 {
        step(i);
    }
    let steps = 5;
    BYTES.store(0, Ordering::Relaxed);
    BIG_SIZE.store(kv_bytes, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
    for i in 6..6 + steps {
        step(i);
    }
    COUNTING.store(false, Ordering::Relaxed);
    let per_step = BYTES.load(Ordering::Relaxed) / steps;
    let big = BIG.load(Ordering::Relaxed);
    println!(
        "allocated per steady-state step: {per_step} bytes; allocations of >= {kv_bytes} bytes (one key-value cache) in {steps} steps: {big}"
    );
    assert_eq!(
        big, 0,
        "{steps} steady-state steps made {big} allocation(s) of a key-value cache's size ({kv_bytes} bytes): the cache is not reused"
    );
}

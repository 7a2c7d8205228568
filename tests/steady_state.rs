//! A steady stream of agent steps on a packed backend does not allocate the
//! first pass's key-value cache anew: `Engine::decide` hands the previous
//! step's buffers back to the model (`MultiGameDecisionTransformer::recycle`)
//! and the next pass fills them.
//!
//! Measured with a counting global allocator (this file is its own test
//! binary, with one test, so nothing else allocates meanwhile). The model is
//! sized so that one window's key-value cache (8 blocks x keys and values x
//! 36 tokens x 512 values x 4 bytes = 1.18 MB) dwarfs everything else a
//! step allocates (frames, logits, decisions: tens of KB). Bound: a
//! steady-state step allocates less than a quarter of one cache; without
//! the reuse it allocates at least one whole cache.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use mtro_engine::mgdt::Config;
use mtro_engine::{AgentSpec, Engine, Frame, Observation, StrategySpec};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static BYTES: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts on the side.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            BYTES.fetch_add(layout.size(), Ordering::Relaxed);
        }
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            BYTES.fetch_add(layout.size(), Ordering::Relaxed);
        }
        System.alloc_zeroed(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            BYTES.fetch_add(new_size, Ordering::Relaxed);
        }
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
        .agent(AgentSpec::new("Breakout", StrategySpec::named("mgdt")).with_seed(1))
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
    COUNTING.store(true, Ordering::Relaxed);
    for i in 6..6 + steps {
        step(i);
    }
    COUNTING.store(false, Ordering::Relaxed);
    let per_step = BYTES.load(Ordering::Relaxed) / steps;
    println!("allocated per steady-state step: {per_step} bytes (one key-value cache: {kv_bytes})");
    assert!(
        per_step < kv_bytes / 4,
        "a steady-state step allocated {per_step} bytes, the key-value cache is {kv_bytes}: it is not reused"
    );
}

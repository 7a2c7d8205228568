//! A small persistent worker pool: the calling thread plus `threads - 1`
//! pinned workers run one job at a time.
//!
//! Persistent threads matter because one agent step runs ~40 matmuls of a
//! millisecond or less each: spawning, or waking a sleeping thread through
//! the OS for every one, would cost a visible share of the step. Workers spin
//! briefly on an atomic before they sleep on a condvar, so back-to-back
//! matmuls find them awake, while an idle pool costs no CPU.
//!
//! Jobs are self-scheduling: every thread that joins a job takes work units
//! from shared counters until none are left, and the caller never waits for
//! a worker that has not joined yet. On a VM whose 2 vCPUs are shared with
//! other processes a descheduled worker then costs at most the unit it
//! holds, not the whole matmul (with a static split the measured step time
//! on a loaded machine was worse with 2 threads than with 1).

use std::cell::{Cell, UnsafeCell};
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use crate::kind::KernelError;
use crate::scratch::Scratch;

/// How many times a waiting thread polls before it yields or sleeps: about
/// 50-100 us, longer than the gap between two matmuls of one forward pass.
const SPIN: u32 = 1 << 14;

/// `claim` layout: job epoch in the high 32 bits, `CLOSED` flag, then the
/// number of workers currently inside the job.
const CLOSED: u64 = 1 << 31;
const ACTIVE: u64 = CLOSED - 1;

type Job = dyn Fn() + Sync;

struct Shared {
    threads: usize,
    /// Bumped (under `lock`) each time a job is published.
    epoch: AtomicU64,
    /// Who may still join the current job; see `CLOSED`.
    claim: AtomicU64,
    shutdown: AtomicBool,
    /// The first panic payload of a worker in the current job.
    panic: Mutex<Option<Box<dyn std::any::Any + Send>>>,
    /// The current job; written only by the publishing caller while no
    /// worker is inside a job (claim closed and active == 0).
    job: UnsafeCell<Option<*const Job>>,
    lock: Mutex<()>,
    start: Condvar,
    done: Condvar,
}

// SAFETY: `job` is only written by the thread holding `Pool::run_lock` while
// no worker is inside a job (see `claim`), and the pointee is `Sync`.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

/// A persistent pool of worker threads for the kernels.
///
/// `threads` counts the calling thread: a pool of 2 has one worker thread.
/// Worker `i` is pinned to the `i`-th CPU of the process's affinity mask
/// (Linux; best effort, silently unpinned where the OS refuses). The caller
/// is never pinned: the pool must not change the affinity of a thread it
/// does not own.
///
/// One job runs at a time; concurrent [`Pool::run`] calls from different
/// threads queue up. Calling `run` (or a kernel's `forward`) from inside a
/// job of the same pool is a programmer error and panics instead of
/// deadlocking.
///
/// ```
/// use std::sync::atomic::{AtomicUsize, Ordering};
/// let pool = mgdt_kernels::Pool::new(2)?;
/// let sum = AtomicUsize::new(0);
/// pool.run(4, |part| {
///     sum.fetch_add(part + 1, Ordering::Relaxed);
/// });
/// assert_eq!(sum.into_inner(), 1 + 2 + 3 + 4);
/// # Ok::<(), mgdt_kernels::KernelError>(())
/// ```
pub struct Pool {
    shared: Arc<Shared>,
    handles: Vec<JoinHandle<()>>,
    run_lock: Mutex<()>,
    pub(crate) scratch: Mutex<Scratch>,
}

thread_local! {
    /// Address of the pool whose job this thread is running (0 = none).
    static IN_JOB: Cell<usize> = const { Cell::new(0) };
}

impl Pool {
    /// A pool of `threads` threads in all (the caller plus `threads - 1`
    /// workers).
    ///
    /// # Errors
    /// [`KernelError::ZeroThreads`] for `threads == 0`;
    /// [`KernelError::Spawn`] when the OS cannot start a worker.
    pub fn new(threads: usize) -> Result<Pool, KernelError> {
        if threads == 0 {
            return Err(KernelError::ZeroThreads);
        }
        let shared = Arc::new(Shared {
            threads,
            epoch: AtomicU64::new(0),
            claim: AtomicU64::new(CLOSED),
            shutdown: AtomicBool::new(false),
            panic: Mutex::new(None),
            job: UnsafeCell::new(None),
            lock: Mutex::new(()),
            start: Condvar::new(),
            done: Condvar::new(),
        });
        let cpus = allowed_cpus();
        let mut pool = Pool {
            shared: shared.clone(),
            handles: Vec::with_capacity(threads - 1),
            run_lock: Mutex::new(()),
            scratch: Mutex::new(Scratch::default()),
        };
        for index in 1..threads {
            let shared = shared.clone();
            let cpu = if cpus.is_empty() {
                None
            } else {
                Some(cpus[index % cpus.len()])
            };
            let handle = std::thread::Builder::new()
                .name(format!("mgdt-kernels-{index}"))
                .spawn(move || worker(shared, cpu))
                .map_err(|source| KernelError::Spawn { index, source })?;
            // Pushed one by one so Drop joins the ones already started if a
            // later spawn fails.
            pool.handles.push(handle);
        }
        Ok(pool)
    }

    /// A pool with one thread per CPU this process may use
    /// ([`std::thread::available_parallelism`], 1 if unknown).
    ///
    /// # Errors
    /// [`KernelError::Spawn`] when the OS cannot start a worker.
    pub fn with_default_threads() -> Result<Pool, KernelError> {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        Pool::new(n)
    }

    /// Total number of threads, the caller included.
    pub fn threads(&self) -> usize {
        self.shared.threads
    }

    /// Runs `f(part)` exactly once for every `part` in `0..parts` and
    /// returns when all are done. Parts are handed out dynamically to the
    /// threads that are running (the caller always takes part), so a part
    /// must not wait for another part.
    ///
    /// # Panics
    /// Re-raises a panic of any part (after the job finished); panics when
    /// called from inside a job of this same pool.
    pub fn run<F: Fn(usize) + Sync>(&self, parts: usize, f: F) {
        let next = AtomicUsize::new(0);
        self.run_job(&|| loop {
            let part = next.fetch_add(1, Ordering::Relaxed);
            if part >= parts {
                break;
            }
            f(part);
        });
    }

    /// Locks the pool's scratch buffers for one kernel call.
    pub(crate) fn lock_scratch(&self) -> MutexGuard<'_, Scratch> {
        self.assert_not_in_job();
        self.scratch.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn assert_not_in_job(&self) {
        let me = Arc::as_ptr(&self.shared) as usize;
        if IN_JOB.with(|c| c.get()) == me {
            panic!("mgdt_kernels::Pool used re-entrantly from inside one of its own jobs");
        }
    }

    /// Runs `f` on the calling thread and on every worker that wakes up
    /// before the caller's own `f` returns; returns once every thread that
    /// joined has left. `f` must take its work from shared counters and
    /// must finish all of it even if it runs on the caller alone.
    pub(crate) fn run_job(&self, f: &(dyn Fn() + Sync + '_)) {
        self.assert_not_in_job();
        let me = Arc::as_ptr(&self.shared) as usize;
        let shared = &*self.shared;
        if shared.threads == 1 {
            let prev = IN_JOB.with(|c| c.replace(me));
            let r = catch_unwind(AssertUnwindSafe(f));
            IN_JOB.with(|c| c.set(prev));
            if let Err(e) = r {
                resume_unwind(e);
            }
            return;
        }
        let _serial = self.run_lock.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: the lifetime of `f` is erased for the workers; this
        // function does not return (or unwind) before every worker that
        // joined has left, and no worker can join after `CLOSED` is set.
        let ptr: *const Job =
            unsafe { std::mem::transmute::<&(dyn Fn() + Sync + '_), &'static Job>(f) };
        {
            let _g = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            let epoch = shared.epoch.load(Ordering::Relaxed) + 1;
            // SAFETY: the previous job is closed with no worker inside.
            unsafe { *shared.job.get() = Some(ptr) };
            shared
                .claim
                .store((epoch & 0xffff_ffff) << 32, Ordering::Release);
            shared.epoch.store(epoch, Ordering::Release);
            shared.start.notify_all();
        }
        let prev = IN_JOB.with(|c| c.replace(me));
        let mine = catch_unwind(AssertUnwindSafe(f));
        IN_JOB.with(|c| c.set(prev));
        shared.claim.fetch_or(CLOSED, Ordering::AcqRel);
        let mut spins = 0u32;
        while shared.claim.load(Ordering::Acquire) & ACTIVE != 0 && spins < SPIN {
            std::hint::spin_loop();
            spins += 1;
        }
        if shared.claim.load(Ordering::Acquire) & ACTIVE != 0 {
            let mut g = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            while shared.claim.load(Ordering::Acquire) & ACTIVE != 0 {
                g = shared.done.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        }
        // SAFETY: closed, and no worker is inside.
        unsafe { *shared.job.get() = None };
        if let Err(e) = mine {
            resume_unwind(e);
        }
        let worker_panic = shared
            .panic
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take();
        if let Some(e) = worker_panic {
            resume_unwind(e);
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        {
            let _g = self.shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            self.shared.shutdown.store(true, Ordering::Release);
            self.shared.epoch.fetch_add(1, Ordering::Release);
            self.shared.start.notify_all();
        }
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool")
            .field("threads", &self.threads())
            .finish()
    }
}

fn worker(shared: Arc<Shared>, cpu: Option<usize>) {
    if let Some(cpu) = cpu {
        pin_to(cpu);
    }
    let pool_addr = Arc::as_ptr(&shared) as usize;
    let mut seen = 0u64;
    loop {
        let mut spins = 0u32;
        let mut epoch = shared.epoch.load(Ordering::Acquire);
        while epoch == seen && spins < SPIN {
            std::hint::spin_loop();
            spins += 1;
            epoch = shared.epoch.load(Ordering::Acquire);
        }
        if epoch == seen {
            let mut g = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            loop {
                epoch = shared.epoch.load(Ordering::Acquire);
                if epoch != seen {
                    break;
                }
                g = shared.start.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        }
        seen = epoch;
        if shared.shutdown.load(Ordering::Acquire) {
            return;
        }
        if !try_join(&shared, epoch) {
            // Too late: the caller already finished this job.
            continue;
        }
        // SAFETY: joined an open job of this epoch, so the caller keeps the
        // pointer valid until we leave (Acquire on `claim` orders the read).
        let job = unsafe { *shared.job.get() };
        if let Some(job) = job {
            let prev = IN_JOB.with(|c| c.replace(pool_addr));
            // SAFETY: as above.
            let r = catch_unwind(AssertUnwindSafe(|| unsafe { (*job)() }));
            IN_JOB.with(|c| c.set(prev));
            if let Err(e) = r {
                let mut slot = shared.panic.lock().unwrap_or_else(|e| e.into_inner());
                slot.get_or_insert(e);
            }
        }
        let before = shared.claim.fetch_sub(1, Ordering::AcqRel);
        if before & CLOSED != 0 && before & ACTIVE == 1 {
            let _g = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            shared.done.notify_all();
        }
    }
}

/// Enters the job of `epoch` unless it is closed (or already replaced).
fn try_join(shared: &Shared, epoch: u64) -> bool {
    let mut v = shared.claim.load(Ordering::Acquire);
    loop {
        if v >> 32 != epoch & 0xffff_ffff || v & CLOSED != 0 {
            return false;
        }
        match shared
            .claim
            .compare_exchange_weak(v, v + 1, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => return true,
            Err(now) => v = now,
        }
    }
}

/// Waits (spinning, then yielding the CPU) until `done()`; for the short
/// waits inside a job, e.g. for the activations to be packed.
pub(crate) fn wait_until(done: impl Fn() -> bool) {
    let mut spins = 0u32;
    while !done() {
        if spins < SPIN {
            std::hint::spin_loop();
            spins += 1;
        } else {
            std::thread::yield_now();
        }
    }
}

#[cfg(target_os = "linux")]
fn allowed_cpus() -> Vec<usize> {
    // SAFETY: cpu_set_t is plain data; sched_getaffinity fills it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

#[cfg(not(target_os = "linux"))]
fn allowed_cpus() -> Vec<usize> {
    Vec::new()
}

#[cfg(target_os = "linux")]
fn pin_to(cpu: usize) {
    // SAFETY: cpu_set_t is plain data; pinning the current thread only.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        // Best effort: a refused pin (cgroup, container) leaves the worker
        // floating, which is slower but correct.
        let _ = libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

#[cfg(not(target_os = "linux"))]
fn pin_to(_cpu: usize) {}

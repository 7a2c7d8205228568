//! A small persistent worker pool: the calling thread plus `threads - 1`
//! pinned workers run one job at a time.
//!
//! Persistent threads matter because one agent step runs ~40 matmuls of a
//! millisecond or less each: spawning, or waking a sleeping thread through
//! the OS for every one, would cost a visible share of the step. Workers spin
//! briefly on an atomic before they sleep on a condvar, so back-to-back
//! matmuls find them awake, while an idle pool costs no CPU.

use std::cell::{Cell, UnsafeCell};
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use crate::scratch::Scratch;
use crate::KernelError;

/// How many times a waiting thread polls before it yields or sleeps: about
/// 50-100 us, longer than the gap between two matmuls of one forward pass.
const SPIN: u32 = 1 << 14;

type Job = dyn Fn(usize) + Sync;

struct Shared {
    threads: usize,
    /// Bumped (under `lock`) each time a job is published.
    epoch: AtomicU64,
    /// Workers that have not finished the current job.
    pending: AtomicUsize,
    shutdown: AtomicBool,
    panicked: AtomicBool,
    /// The current job; written only while no worker runs (pending == 0),
    /// read by workers after they observe the epoch bump (Acquire).
    job: UnsafeCell<Option<*const Job>>,
    lock: Mutex<()>,
    start: Condvar,
    done: Condvar,
    barrier: SpinBarrier,
}

// SAFETY: `job` is only written by the thread holding `Pool::run_lock` while
// no worker reads it (between jobs), and the pointee is `Sync`.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

/// A persistent pool of worker threads for the kernels.
///
/// `threads` counts the calling thread: a pool of 2 has one worker thread,
/// and [`Pool::run`] runs part 0 on the caller. Worker `i` is pinned to the
/// `i`-th CPU of the process's affinity mask (Linux; best effort, silently
/// unpinned where the OS refuses). The caller is never pinned: the pool must
/// not change the affinity of a thread it does not own.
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
/// pool.run(|part, parts| {
///     assert_eq!(parts, 2);
///     sum.fetch_add(part + 1, Ordering::Relaxed);
/// });
/// assert_eq!(sum.into_inner(), 3);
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
            pending: AtomicUsize::new(0),
            shutdown: AtomicBool::new(false),
            panicked: AtomicBool::new(false),
            job: UnsafeCell::new(None),
            lock: Mutex::new(()),
            start: Condvar::new(),
            done: Condvar::new(),
            barrier: SpinBarrier::new(threads),
        });
        let cpus = allowed_cpus();
        let mut pool = Pool {
            shared: shared.clone(),
            handles: Vec::with_capacity(threads - 1),
            run_lock: Mutex::new(()),
            scratch: Mutex::new(Scratch::default()),
        };
        for part in 1..threads {
            let shared = shared.clone();
            let cpu = if cpus.is_empty() {
                None
            } else {
                Some(cpus[part % cpus.len()])
            };
            let handle = std::thread::Builder::new()
                .name(format!("mgdt-kernels-{part}"))
                .spawn(move || worker(shared, part, cpu))
                .map_err(|source| KernelError::Spawn {
                    index: part,
                    source,
                })?;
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

    /// Runs `f(part, parts)` once for every `part` in `0..parts`
    /// (`parts == self.threads()`), concurrently, and returns when all are
    /// done. Part 0 runs on the calling thread.
    ///
    /// # Panics
    /// Re-raises a panic of any part (after all parts finished); panics when
    /// called from inside a job of this same pool.
    pub fn run<F: Fn(usize, usize) + Sync>(&self, f: F) {
        let parts = self.threads();
        self.dispatch(&|part| f(part, parts));
    }

    /// The barrier all parts of the current job may use (every part must
    /// call it the same number of times).
    pub(crate) fn barrier(&self) -> &SpinBarrier {
        &self.shared.barrier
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

    fn dispatch(&self, f: &(dyn Fn(usize) + Sync + '_)) {
        self.assert_not_in_job();
        let me = Arc::as_ptr(&self.shared) as usize;
        let shared = &*self.shared;
        if shared.threads == 1 {
            let prev = IN_JOB.with(|c| c.replace(me));
            let r = catch_unwind(AssertUnwindSafe(|| f(0)));
            IN_JOB.with(|c| c.set(prev));
            if let Err(e) = r {
                resume_unwind(e);
            }
            return;
        }
        let _serial = self.run_lock.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: the lifetime of `f` is erased for the workers; this
        // function does not return (or unwind) before every worker has
        // finished with it, see the wait below.
        let ptr: *const Job =
            unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync + '_), &'static Job>(f) };
        {
            let _g = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            // SAFETY: no worker runs a job now (pending == 0 after the last
            // wait), so nobody reads `job` concurrently.
            unsafe { *shared.job.get() = Some(ptr) };
            shared.panicked.store(false, Ordering::Relaxed);
            shared.pending.store(shared.threads - 1, Ordering::Relaxed);
            shared.epoch.fetch_add(1, Ordering::Release);
            shared.start.notify_all();
        }
        let prev = IN_JOB.with(|c| c.replace(me));
        let mine = catch_unwind(AssertUnwindSafe(|| f(0)));
        IN_JOB.with(|c| c.set(prev));
        // Wait for the workers: spin first (they usually finish within
        // microseconds of us), then sleep.
        let mut spins = 0u32;
        while shared.pending.load(Ordering::Acquire) != 0 && spins < SPIN {
            std::hint::spin_loop();
            spins += 1;
        }
        if shared.pending.load(Ordering::Acquire) != 0 {
            let mut g = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            while shared.pending.load(Ordering::Acquire) != 0 {
                g = shared.done.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        }
        // SAFETY: all workers are done with the job.
        unsafe { *shared.job.get() = None };
        if let Err(e) = mine {
            resume_unwind(e);
        }
        if shared.panicked.load(Ordering::Relaxed) {
            panic!("a mgdt_kernels::Pool worker panicked while running a job");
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

fn worker(shared: Arc<Shared>, part: usize, cpu: Option<usize>) {
    if let Some(cpu) = cpu {
        pin_to(cpu);
    }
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
        // SAFETY: the job was published before the epoch bump we observed
        // with Acquire, and stays valid until we decrement `pending`.
        let job = unsafe { *shared.job.get() };
        if let Some(job) = job {
            let pool_addr = Arc::as_ptr(&shared) as usize;
            let prev = IN_JOB.with(|c| c.replace(pool_addr));
            // SAFETY: see above.
            let r = catch_unwind(AssertUnwindSafe(|| unsafe { (*job)(part) }));
            IN_JOB.with(|c| c.set(prev));
            if r.is_err() {
                shared.panicked.store(true, Ordering::Relaxed);
            }
        }
        if shared.pending.fetch_sub(1, Ordering::AcqRel) == 1 {
            let _g = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            shared.done.notify_all();
        }
    }
}

/// A reusable barrier for the parts of one job: spins, then yields, so a
/// descheduled part (2 shared vCPUs) does not make the others burn a whole
/// time slice.
pub(crate) struct SpinBarrier {
    n: usize,
    count: AtomicUsize,
    generation: AtomicUsize,
}

impl SpinBarrier {
    fn new(n: usize) -> SpinBarrier {
        SpinBarrier {
            n,
            count: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
        }
    }

    /// Blocks until all `n` parts of the job have called `wait`.
    pub(crate) fn wait(&self) {
        if self.n == 1 {
            return;
        }
        let gen = self.generation.load(Ordering::Acquire);
        if self.count.fetch_add(1, Ordering::AcqRel) + 1 == self.n {
            self.count.store(0, Ordering::Relaxed);
            self.generation.fetch_add(1, Ordering::Release);
        } else {
            let mut spins = 0u32;
            while self.generation.load(Ordering::Acquire) == gen {
                if spins < SPIN {
                    std::hint::spin_loop();
                    spins += 1;
                } else {
                    std::thread::yield_now();
                }
            }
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

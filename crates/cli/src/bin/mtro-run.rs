//! `mtro-run`: plays Atari episodes with the Multi-Game Decision Transformer
//! and a target-return strategy, and writes the numbers a paper reports.
//!
//! ```text
//! mtro-run --game Breakout --episodes 50 [--strategy mtro,mgdt] [--stats stats] [--out DIR]
//! mtro-run --game Breakout --episodes 50 --weights random --random-size tiny --strategy mgdt
//! mtro-run --game paper39 --strategy mgdt,naive,mtro-no-barp,mtro-no-derd,mtro --shard 3/16 --out runs/s3
//! mtro-run report runs/s0 runs/s1 ... --out runs/all
//! ```
//!
//! See `docs/mtro-run.md`. Exit status: 0 done; 2 a user or input error
//! (one paragraph, before any episode starts); 1 a runtime failure (I/O,
//! the emulator); 130 / 143 stopped by SIGINT / SIGTERM at the next step,
//! every finished episode kept and the episodes in flight saved (`--resume`
//! continues).

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::Arc;

use clap::Parser;
use mtro_cli::exit_on_error;
use mtro_cli::run::args::{Cli, Command};
use mtro_cli::run::exec::{self, Outcome};

fn main() {
    let cli = Cli::parse();
    if let Some(n) = cli.run.threads.filter(|&n| n > 0) {
        // Before any thread pool exists: candle's matrix products size
        // rayon's pool from this variable.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    exit_on_error(real_main(cli));
}

/// Blocks SIGINT and SIGTERM in every thread (this runs before any thread
/// starts, and threads inherit the mask) and takes them on a thread of its
/// own with `sigwait`, which says which signal came: the first sets `stop`
/// and `signal`, a second exits at once with 128 + its number.
fn catch_signals(stop: Arc<AtomicBool>, signal: Arc<AtomicI32>) -> anyhow::Result<()> {
    // SAFETY: plain libc calls on a local, initialised signal set.
    let set = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        let rc = libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
        if rc != 0 {
            anyhow::bail!(
                "cannot block SIGINT/SIGTERM: {}",
                std::io::Error::from_raw_os_error(rc)
            );
        }
        set
    };
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || loop {
            let mut sig: libc::c_int = 0;
            // SAFETY: `set` is a valid signal set, `sig` a valid out pointer.
            if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
                continue;
            }
            if signal.swap(sig, Ordering::SeqCst) != 0 {
                // A second signal: stop now (episodes.jsonl holds only
                // complete lines or at most one partial last line, which
                // --resume cuts off; the last snapshot stays valid).
                eprintln!("mtro-run: second signal, exiting now");
                std::process::exit(128 + sig);
            }
            stop.store(true, Ordering::SeqCst);
            eprintln!(
                "mtro-run: {} received: stopping after the current step, saving the episodes \
                 in flight (again to exit now)",
                if sig == libc::SIGTERM {
                    "SIGTERM"
                } else {
                    "SIGINT"
                }
            );
        })
        .map_err(|e| anyhow::anyhow!("cannot start the signal thread: {e}"))?;
    Ok(())
}

fn real_main(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Report(r)) => exec::report(&r),
        None => {
            let stop = Arc::new(AtomicBool::new(false));
            let signal = Arc::new(AtomicI32::new(0));
            catch_signals(stop.clone(), signal.clone())?;
            match exec::run(&cli.run, stop)? {
                Outcome::Completed => Ok(()),
                Outcome::Interrupted => {
                    std::process::exit(128 + signal.load(Ordering::SeqCst).max(1))
                }
            }
        }
    }
}

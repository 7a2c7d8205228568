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
//! See `docs/mtro-run.md`. User errors print one paragraph and exit with
//! status 2 before any episode starts; Ctrl-C / SIGTERM stop at the next
//! step, keep every finished episode and exit with status 130 (`--resume`
//! continues).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::Parser;
use mtro_cli::exit_on_error;
use mtro_cli::run::args::{Cli, Command};
use mtro_cli::run::exec::{self, Outcome, INTERRUPTED_EXIT};

fn main() {
    let cli = Cli::parse();
    if let Some(n) = cli.run.threads.filter(|&n| n > 0) {
        // Before any thread pool exists: candle's matrix products size
        // rayon's pool from this variable.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    exit_on_error(real_main(cli));
}

fn real_main(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Report(r)) => exec::report(&r.dirs, &r.out, r.plot, &r.summary.options()),
        None => {
            let stop = Arc::new(AtomicBool::new(false));
            let flag = stop.clone();
            ctrlc::set_handler(move || {
                if flag.swap(true, Ordering::SeqCst) {
                    // A second signal: stop now (episodes.jsonl holds only
                    // complete lines or at most one partial last line,
                    // which --resume cuts off).
                    eprintln!("mtro-run: second interrupt, exiting now");
                    std::process::exit(INTERRUPTED_EXIT);
                }
                eprintln!(
                    "mtro-run: interrupt received: stopping after the current step (again to exit now)"
                );
            })
            .map_err(|e| anyhow::anyhow!("cannot install the Ctrl-C handler: {e}"))?;
            match exec::run(&cli.run, stop)? {
                Outcome::Completed => Ok(()),
                Outcome::Interrupted => std::process::exit(INTERRUPTED_EXIT),
            }
        }
    }
}

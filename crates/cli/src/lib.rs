//! Shared pieces of the command-line tools (`mtro-run`, `mtro-stats`,
//! `mgdt-forward`, `mgdt-bench`): error reporting, atomic files, tensor files.

pub mod plot;
pub mod run;
pub mod tensors;

use std::io::Write;
use std::path::Path;

/// Exit code of every user error (bad flag, bad file): the tools never panic on input.
pub const USER_ERROR_EXIT: i32 = 2;

/// Exit code of a runtime failure (I/O, the emulator, the model) after the
/// input was accepted.
pub const RUNTIME_ERROR_EXIT: i32 = 1;

/// Marks an error as a runtime failure ([`RUNTIME_ERROR_EXIT`]) rather than
/// bad input; [`exit_on_error`] looks for it anywhere in the chain.
#[derive(Debug, thiserror::Error)]
#[error("{0:#}")]
pub struct RuntimeFailure(pub anyhow::Error);

/// Wraps `e` as a [`RuntimeFailure`].
pub fn runtime(e: anyhow::Error) -> anyhow::Error {
    anyhow::Error::new(RuntimeFailure(e))
}

/// The exit status of an error: [`RUNTIME_ERROR_EXIT`] for a
/// [`RuntimeFailure`], else [`USER_ERROR_EXIT`].
pub fn exit_code(e: &anyhow::Error) -> i32 {
    if e.chain().any(|c| c.is::<RuntimeFailure>()) {
        RUNTIME_ERROR_EXIT
    } else {
        USER_ERROR_EXIT
    }
}

/// Prints an error with its whole context chain as one paragraph and exits
/// with [`exit_code`]; returns normally on success.
pub fn exit_on_error(result: anyhow::Result<()>) {
    if let Err(e) = result {
        let tool = std::env::args()
            .next()
            .and_then(|a| {
                Path::new(&a)
                    .file_name()
                    .map(|f| f.to_string_lossy().into_owned())
            })
            .unwrap_or_else(|| "mtro".into());
        eprintln!("{tool}: error: {e:#}");
        std::process::exit(exit_code(&e));
    }
}

/// A name for a temporary file beside `name` that no other process, on
/// this host or another sharing the folder, picks: the pid (every
/// container's process may be pid 1) plus 64 random bits.
pub fn temp_name(name: &str) -> String {
    format!(
        ".{name}.tmp-{}-{:016x}",
        std::process::id(),
        rand::random::<u64>()
    )
}

/// Writes a file atomically: into a temporary file beside it, then renamed,
/// so an interrupted run never leaves a half-written file under the real name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    use anyhow::Context;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().context("the path names no file")?;
    let tmp = dir.join(temp_name(&name.to_string_lossy()));
    let mut f = std::fs::File::create(&tmp).with_context(|| {
        format!(
            "cannot create {} (is the directory writable?)",
            tmp.display()
        )
    })?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// An exclusive `flock` on a folder's lock file, held until dropped (the
/// kernel releases it when the process dies, also on SIGKILL).
#[derive(Debug)]
pub struct FolderLock {
    _file: std::fs::File,
}

/// Name of the lock file inside a locked folder.
pub const LOCK_FILE: &str = ".mtro.lock";

impl FolderLock {
    /// Locks `dir` (creating its lock file); `what` names the folder in the
    /// error (e.g. `--out runs/x`) when another process holds the lock.
    pub fn acquire(dir: &Path, what: &str) -> anyhow::Result<FolderLock> {
        use anyhow::Context;
        use std::os::fd::AsRawFd;
        let path = dir.join(LOCK_FILE);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("{what}: cannot create the lock file {}", path.display()))?;
        // SAFETY: flock on a file descriptor this function owns.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                anyhow::bail!(
                    "{what}: another process (an mtro-run on this or another host) is writing \
                     this folder: it holds the lock on {}; wait for it to end, or choose another \
                     folder",
                    path.display()
                );
            }
            return Err(e).with_context(|| format!("{what}: cannot lock {}", path.display()));
        }
        Ok(FolderLock { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporary_names_differ_within_one_process() {
        // Two writers with the same pid (two containers' pid 1) differ by
        // the random suffix; so do two calls here.
        let (a, b) = (temp_name("run.json"), temp_name("run.json"));
        assert_ne!(a, b);
        assert!(a.starts_with(&format!(".run.json.tmp-{}-", std::process::id())));
        assert_eq!(a.len(), b.len());
    }

    #[test]
    fn runtime_failures_are_told_apart_from_user_errors() {
        let user = anyhow::anyhow!("--batch: expected at least 1");
        assert_eq!(exit_code(&user), USER_ERROR_EXIT);
        let rt = runtime(anyhow::anyhow!("disk full")).context("the run failed");
        assert_eq!(exit_code(&rt), RUNTIME_ERROR_EXIT);
        assert_eq!(format!("{rt:#}"), "the run failed: disk full");
    }

    #[test]
    fn a_folder_lock_is_exclusive_until_dropped() {
        let d = tempfile::tempdir().unwrap();
        let a = FolderLock::acquire(d.path(), "--out x").unwrap();
        let e = format!(
            "{:#}",
            FolderLock::acquire(d.path(), "--out x").unwrap_err()
        );
        assert!(
            e.contains("another process") && e.contains(LOCK_FILE),
            "{e}"
        );
        drop(a);
        FolderLock::acquire(d.path(), "--out x").unwrap();
    }
}

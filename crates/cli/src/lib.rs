//! Shared pieces of the command-line tools (`mtro-run`, `mtro-stats`,
//! `mgdt-forward`, `mgdt-bench`): error reporting, atomic files, tensor files.

pub mod plot;
pub mod run;
pub mod tensors;

use std::io::Write;
use std::path::Path;

/// Exit code of every user error (bad flag, bad file): the tools never panic on input.
pub const USER_ERROR_EXIT: i32 = 2;

/// Prints an error with its whole context chain as one paragraph and exits
/// with [`USER_ERROR_EXIT`]; returns normally on success.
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
        std::process::exit(USER_ERROR_EXIT);
    }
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
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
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

//! Finding a game's ROM file (`<rom>.bin`).
//!
//! Order: an explicit folder (`--rom-dir`, [`crate::EnvConfig::rom_dir`]),
//! then the `MTRO_ROM_DIR` environment variable, then the `roms/` folder of
//! the installed Python package `ale_py` (whose wheel ships the ROMs). The
//! first place that is configured is the only one searched: a ROM missing from
//! a folder the user named is an error, never a silent fallback.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::error::{Result, RolloutError};
use crate::games::Game;

/// Environment variable naming a folder of ROM files.
pub const ROM_DIR_ENV: &str = "MTRO_ROM_DIR";

/// Largest cartridge image Stella (inside ALE) reads; larger files are not ROMs.
const MAX_ROM_BYTES: u64 = 512 * 1024;

/// The folder the ROMs are taken from, and where that choice came from.
pub fn rom_dir(explicit: Option<&Path>) -> Result<(PathBuf, String)> {
    if let Some(d) = explicit {
        return Ok((d.to_path_buf(), "--rom-dir".to_string()));
    }
    if let Some(d) = std::env::var_os(ROM_DIR_ENV) {
        if !d.is_empty() {
            return Ok((PathBuf::from(d), ROM_DIR_ENV.to_string()));
        }
    }
    ale_py_rom_dir().map(|d| (d, "the installed ale_py package".to_string()))
}

/// The `roms` folder of the installed `ale_py` package, asked of `python3`
/// once per process.
fn ale_py_rom_dir() -> Result<PathBuf> {
    static DIR: OnceLock<std::result::Result<PathBuf, String>> = OnceLock::new();
    DIR.get_or_init(|| {
        let out = Command::new("python3")
            .args([
                "-c",
                "import ale_py, os; print(os.path.dirname(ale_py.__file__))",
            ])
            .output()
            .map_err(|e| format!("could not run python3: {e}"))?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            let last = err.lines().last().unwrap_or("").trim().to_string();
            return Err(format!("python3 could not import ale_py: {last}"));
        }
        let dir = String::from_utf8_lossy(&out.stdout).trim().to_string();
        Ok(Path::new(&dir).join("roms"))
    })
    .clone()
    .map_err(|detail| RolloutError::NoRomDir { detail })
}

/// The checked path of `game`'s ROM file.
pub fn find_rom(game: &'static Game, explicit_dir: Option<&Path>) -> Result<PathBuf> {
    let (dir, source_desc) = rom_dir(explicit_dir)?;
    let path = dir.join(format!("{}.bin", game.rom));
    if !path.exists() {
        return Err(RolloutError::RomNotFound {
            game: game.name,
            rom: game.rom,
            path,
            source_desc,
        });
    }
    check_rom_file(&path)?;
    Ok(path)
}

/// The ROM stem exactly as ALE 0.6 derives it from a path: the last path
/// component up to its first `.`, lower-cased.
pub fn ale_rom_stem(path: &Path) -> Option<String> {
    let name = path.file_name()?.to_str()?;
    let stem = name.split('.').next()?;
    Some(stem.to_ascii_lowercase())
}

/// Checks that `path` is a readable, plausibly sized file whose name ALE maps
/// to one of the table's games. ALE itself calls `exit()` on any of these
/// failures, so they must be caught before it sees the file.
pub fn check_rom_file(path: &Path) -> Result<&'static Game> {
    let bad = |reason: String| RolloutError::BadRom {
        path: path.to_path_buf(),
        reason,
    };
    let meta = std::fs::metadata(path).map_err(|e| bad(format!("cannot read it: {e}")))?;
    if !meta.is_file() {
        return Err(bad(
            "expected a ROM file, found a folder or special file".into()
        ));
    }
    if meta.len() == 0 || meta.len() > MAX_ROM_BYTES {
        return Err(bad(format!(
            "expected an Atari 2600 cartridge image of 1 byte to 512 KiB, found {} bytes",
            meta.len()
        )));
    }
    std::fs::File::open(path).map_err(|e| bad(format!("cannot open it: {e}")))?;
    let stem = ale_rom_stem(path)
        .ok_or_else(|| bad("expected a file name like breakout.bin (UTF-8, with a stem)".into()))?;
    crate::games::by_rom(&stem).ok_or_else(|| {
        bad(format!(
            "ALE picks the game from the file name, and {stem:?} is not the ROM name of any of the 60 games (expected e.g. breakout.bin, ms_pacman.bin)"
        ))
    })
}

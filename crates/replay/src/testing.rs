//! Writers of the DQN Replay Dataset's file format, for tests that need
//! real replay logs (this crate's, and the CLI's end-to-end tests).
//!
//! These write the real format (gzip of a NumPy `.npy` v1 file, dopamine's
//! file names); they are not mocks: [`crate::build_from_replay_dir`] reads
//! their output the way it reads the dataset.

use std::fs::File;
use std::io::Write;
use std::path::Path;

use flate2::write::GzEncoder;
use flate2::Compression;

use crate::checkpoint_file_names;

/// The bytes of a `.npy` version 1.0 file: `descr` as NumPy spells it
/// (`<f4`, `|u1`, `<i8`, ...), the shape (empty for 0-d), the raw
/// little-endian data. The header is padded with spaces to a multiple of
/// 64 bytes and ends in a newline, as NumPy writes it. The data length is
/// not checked (so that tests can write malformed files).
pub fn npy_bytes(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let shape_txt = match shape {
        [] => "()".to_string(),
        [d] => format!("({d},)"),
        ds => format!(
            "({})",
            ds.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_txt}, }}");
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// Writes `bytes` gzip-compressed to `path`.
pub fn write_gz(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut gz = GzEncoder::new(File::create(path)?, Compression::fast());
    gz.write_all(bytes)?;
    gz.finish()?.sync_all()
}

/// Writes a gzipped `.npy` file (see [`npy_bytes`]).
pub fn write_npy_gz(path: &Path, descr: &str, shape: &[usize], data: &[u8]) -> std::io::Result<()> {
    write_gz(path, &npy_bytes(descr, shape, data))
}

/// Writes checkpoint `i` of a run into `dir`: `$store$_reward_ckpt.<i>.gz`
/// (float32 `rewards`), `$store$_terminal_ckpt.<i>.gz` (uint8 `terminals`)
/// and `add_count_ckpt.<i>.gz` (0-d int64 `add_count`), the arrays being
/// the buffer's slots `0..capacity`. Lengths are written as given (a
/// mismatch is the caller's choice).
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// // capacity 4, checkpoint 0: slots 0..=2 hold one episode of return 2
/// mtro_replay::testing::write_replay_checkpoint(
///     dir.path(), 0, &[1.0, 0.0, 1.0, 0.0], &[0, 0, 1, 0], 3).unwrap();
/// let cfg = mtro_replay::BuildConfig::new("Pong", 1);
/// let s = mtro_replay::build_from_replay_dir(dir.path(), &cfg, &mut |_| {}).unwrap();
/// assert_eq!((s.episodes, s.n[22]), (1, 1));
/// ```
pub fn write_replay_checkpoint(
    dir: &Path,
    i: u32,
    rewards: &[f32],
    terminals: &[u8],
    add_count: i64,
) -> std::io::Result<()> {
    let [rn, tn, an] = checkpoint_file_names(i);
    let rb: Vec<u8> = rewards.iter().flat_map(|r| r.to_le_bytes()).collect();
    write_npy_gz(&dir.join(rn), "<f4", &[rewards.len()], &rb)?;
    write_npy_gz(&dir.join(tn), "|u1", &[terminals.len()], terminals)?;
    write_npy_gz(&dir.join(an), "<i8", &[], &add_count.to_le_bytes())
}

/// Plays dopamine's logged circular buffer of `capacity` slots over a
/// chronological stream of `(reward, terminal)` transitions and writes the
/// checkpoints it would save: checkpoint `k` whenever the cursor reaches
/// `capacity - 1` (add_count `k capacity + capacity - 1`), holding the whole
/// buffer including slots left from before; and, with `write_final`, a
/// final checkpoint storing the cursor when transitions were added after
/// the last regular one. Returns the number of checkpoints written.
pub fn write_replay_run(
    dir: &Path,
    transitions: &[(f32, u8)],
    capacity: usize,
    write_final: bool,
) -> std::io::Result<u32> {
    assert!(capacity >= 2, "a buffer of at least 2 slots");
    let mut rewards = vec![0.0f32; capacity];
    let mut terminals = vec![0u8; capacity];
    let mut written = 0u32;
    let mut add_count = 0usize;
    for &(r, t) in transitions {
        let slot = add_count % capacity;
        rewards[slot] = r;
        terminals[slot] = t;
        add_count += 1;
        if add_count % capacity == capacity - 1 {
            write_replay_checkpoint(dir, written, &rewards, &terminals, add_count as i64)?;
            written += 1;
        }
    }
    if write_final && add_count % capacity != capacity - 1 {
        let cursor = add_count % capacity;
        write_replay_checkpoint(dir, written, &rewards, &terminals, cursor as i64)?;
        written += 1;
    }
    Ok(written)
}

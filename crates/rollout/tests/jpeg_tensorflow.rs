//! The JPEG round trip against TensorFlow's own: `tests/data/tf-jpeg-digests.tsv`
//! holds the SHA-256 of what TensorFlow 2.21's `encode_jpeg(quality=95)` /
//! `decode_jpeg` (defaults) made of 300 real emulator frames of six games
//! (written by `tests/data/make_tf_jpeg_digests.py`, whose docstring defines
//! the frames). This test regenerates the same frames on the crate's own
//! ALE 0.6 (the six games agree with ale-py frame for frame, tests/ale_py.rs)
//! and compares the crate's round trip bit for bit: no tolerance, since the
//! model saw exactly TensorFlow's pixels.
//!
//! libjpeg-turbo picks its SIMD code at run time; `JSIMD_FORCENONE=1` makes it
//! run its plain C code (what a build without nasm has), `JSIMD_FORCESSE2=1`
//! the SSE2 code instead of AVX2. [`c_and_sse2_code_paths_match_tensorflow`]
//! reruns the comparison in a child process under each.

mod common;

use std::collections::BTreeMap;

use rollout::ale::{Ale, AleOptions};
use rollout::preprocess::{max_pool, resize_area, JpegCodec};
use rollout::{games, roms};
use sha2::{Digest, Sha256};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/data/tf-jpeg-digests.tsv"
);
/// The trace parameters of make_ale_py_traces.py, which the generator reuses.
const SEED: u32 = 1;
const ACTION_SEED: u64 = 12345;
const FRAMES: usize = 2000;
const EVERY: usize = 40;

fn hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// rom -> [(frame, input sha256, TF output sha256)]
fn fixture() -> BTreeMap<String, Vec<(usize, String, String)>> {
    let text = std::fs::read_to_string(FIXTURE).unwrap();
    assert!(
        text.contains(&format!("every {EVERY} frames")),
        "{FIXTURE}: other frame spacing than this test's"
    );
    let mut out: BTreeMap<String, Vec<_>> = BTreeMap::new();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let c: Vec<&str> = line.split('\t').collect();
        assert_eq!(c.len(), 4, "{FIXTURE}: bad line {line:?}");
        out.entry(c[0].to_string()).or_default().push((
            c[1].parse().unwrap(),
            c[2].to_string(),
            c[3].to_string(),
        ));
    }
    out
}

/// The generator's frames of one game: (k, 84 x 84 frame).
fn frames(rom: &str) -> Vec<(usize, Vec<u8>)> {
    let game = games::by_rom(rom).unwrap();
    let path = roms::find_rom(game, None).expect("ROMs installed by tools/setup.sh");
    let opts = AleOptions {
        seed: SEED,
        repeat_action_probability: 0.0,
    };
    let mut ale = Ale::new(&path, opts).unwrap();
    let minimal = ale.minimal_action_set().to_vec();
    let (w, h) = (ale.width(), ale.height());
    let mut prev = vec![0u8; w * h];
    let mut screen = vec![0u8; w * h];
    ale.screen_grayscale(&mut prev).unwrap();
    let mut x = ACTION_SEED;
    let mut out = vec![];
    for k in 0..FRAMES {
        x = common::lcg(x);
        ale.act(minimal[((x >> 33) % minimal.len() as u64) as usize])
            .unwrap();
        ale.screen_grayscale(&mut screen).unwrap();
        if (k + 1) % EVERY == 0 {
            let pooled = max_pool(&prev, &screen).unwrap();
            out.push((k, resize_area(&pooled, w, h).unwrap()));
        }
        if ale.game_over() {
            ale.reset();
        }
        std::mem::swap(&mut prev, &mut screen);
    }
    out
}

#[test]
fn round_trip_matches_tensorflow_bit_for_bit() {
    let want = fixture();
    assert_eq!(want.values().map(Vec::len).sum::<usize>(), 300);
    let mut codec = JpegCodec::new().unwrap();
    let mut other = JpegCodec::with_quality(90).unwrap();
    let (mut inputs_differ, mut outputs_differ, mut unchanged, mut q90_same) =
        (vec![], vec![], 0, 0);
    for (rom, rows) in &want {
        let got = frames(rom);
        assert_eq!(got.len(), rows.len(), "{rom}");
        for ((k, frame), (wk, win, wout)) in got.into_iter().zip(rows) {
            assert_eq!(k, *wk, "{rom}");
            if hex(&frame) != *win {
                inputs_differ.push(format!("{rom}@{k}"));
                continue;
            }
            let mut f = frame.clone();
            codec.round_trip(&mut f, 84, 84).unwrap();
            unchanged += usize::from(f == frame);
            if hex(&f) != *wout {
                outputs_differ.push(format!("{rom}@{k}"));
            }
            // the comparison can fail: another quality gives other pixels
            let mut g = frame.clone();
            other.round_trip(&mut g, 84, 84).unwrap();
            q90_same += usize::from(hex(&g) == *wout);
        }
    }
    assert!(
        inputs_differ.is_empty(),
        "input frames differ from the generator's (emulator or resize): {inputs_differ:?}"
    );
    assert!(
        outputs_differ.is_empty(),
        "{} of 300 round trips differ from TensorFlow's: {outputs_differ:?}",
        outputs_differ.len()
    );
    assert_eq!(unchanged, 0, "every frame is changed by the round trip");
    assert_eq!(
        q90_same, 0,
        "quality 90 must not reproduce TensorFlow's quality 95"
    );
}

#[test]
fn c_and_sse2_code_paths_match_tensorflow() {
    if std::env::var_os("JSIMD_FORCENONE").is_some()
        || std::env::var_os("JSIMD_FORCESSE2").is_some()
    {
        return; // already the child
    }
    let exe = std::env::current_exe().unwrap();
    for var in ["JSIMD_FORCENONE", "JSIMD_FORCESSE2"] {
        let o = std::process::Command::new(&exe)
            .args(["--exact", "round_trip_matches_tensorflow_bit_for_bit"])
            .env(var, "1")
            .output()
            .unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.success() && text.contains("1 passed"),
            "{var}=1: the round trip differs from TensorFlow's:\n{text}"
        );
    }
}

//! Helpers shared by the integration tests (which run on the real ALE with
//! the ROMs that tools/setup.sh installs).
#![allow(dead_code)]

use rollout::EnvConfig;

/// Short-episode settings so the suite stays fast.
pub fn short(max_steps: u64) -> EnvConfig {
    EnvConfig {
        max_steps,
        ..EnvConfig::default()
    }
}

/// A fresh scratch folder under the target dir.
pub fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("rollout-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// One step of the 64-bit LCG the tests' generated inputs use (Knuth's MMIX
/// constants; the fixture scripts in `tests/data/` step the same one).
pub fn lcg(x: u64) -> u64 {
    x.wrapping_mul(6_364_136_223_846_793_005)
        .wrapping_add(1_442_695_040_888_963_407)
}

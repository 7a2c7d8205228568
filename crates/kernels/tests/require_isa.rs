//! `MTRO_REQUIRE_ISA` end to end: this test binary runs itself again with
//! the variable set, on a test that skips where the CPU lacks AMX (as the
//! AMX kernel tests do), and checks that the skip becomes a failure only
//! where the variable requires AMX.

use std::process::Command;

use mgdt_kernels::require_isa::{skip_or_fail, Isa, REQUIRE_ISA_VAR};
use mgdt_kernels::{cpu_features, Kernel};

/// Skips (or fails) like an AMX kernel test; on an AMX machine it runs.
#[test]
fn amx_or_skip() {
    if let Err(reason) = cpu_features().supports(Kernel::Bf16Amx) {
        skip_or_fail(Isa::Amx, "bf16 AMX kernel", reason);
        return;
    }
    println!("AMX is usable here: ran");
}

/// Runs `amx_or_skip` alone in a child process with `value` as the
/// variable (`None`: unset); returns (success, stderr).
fn run_child(value: Option<&str>) -> (bool, String) {
    let exe = std::env::current_exe().expect("test binary path");
    let mut cmd = Command::new(exe);
    cmd.args([
        "--exact",
        "amx_or_skip",
        "--nocapture",
        "--test-threads",
        "1",
    ]);
    match value {
        Some(v) => cmd.env(REQUIRE_ISA_VAR, v),
        None => cmd.env_remove(REQUIRE_ISA_VAR),
    };
    let out = cmd.output().expect("run the test binary");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout),
    )
}

#[test]
fn the_variable_turns_a_skip_into_a_failure() {
    let has_amx = cpu_features().supports(Kernel::Bf16Amx).is_ok();
    let (ok, log) = run_child(None);
    assert!(ok, "unset: {log}");
    assert_eq!(log.contains("SKIPPED bf16 AMX kernel"), !has_amx, "{log}");
    let (ok, log) = run_child(Some("avx2"));
    assert!(ok, "amx not required: {log}");
    let (ok, log) = run_child(Some("avx2,amx"));
    if has_amx {
        assert!(ok && log.contains("ran"), "AMX present and required: {log}");
    } else {
        assert!(!ok, "AMX absent but required, the test passed: {log}");
        assert!(log.contains("MTRO_REQUIRE_ISA requires amx"), "{log}");
    }
    // A misspelt list fails on any machine rather than requiring nothing.
    let (ok, log) = run_child(Some("amx512"));
    assert!(
        !ok || has_amx,
        "a misspelt list must not pass a skipping test: {log}"
    );
}

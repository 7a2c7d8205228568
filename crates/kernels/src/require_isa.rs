//! Skipped or failed: how a test of an x86 kernel treats a CPU without the
//! instruction set it needs.
//!
//! A kernel test on a CPU without AMX, AVX-512 or AVX2 prints `SKIPPED` and
//! passes, so a suite run on the wrong machine looks green. On a machine
//! known to have the units, set [`REQUIRE_ISA_VAR`] to the instruction sets
//! that must run (`MTRO_REQUIRE_ISA=amx,avx512,avx2`, or `all` for every x86
//! set): every skip
//! site calls [`skip_or_fail`], which then panics instead of skipping.
//!
//! ```
//! use mgdt_kernels::require_isa::{parse_required, Isa};
//! assert_eq!(parse_required("amx, AVX512").unwrap(), vec![Isa::Amx, Isa::Avx512]);
//! assert!(parse_required("avx-512").is_err());
//! ```

use std::fmt;

use crate::{Kernel, Precision};

/// The environment variable that lists the instruction sets a test run
/// requires: a comma-separated list of `amx`, `avx512`, `avx512vnni`,
/// `avxvnni`, `avx2`, `dotprod` (case and spaces ignored), or `all` (every
/// x86 set). Unset or empty requires none.
pub const REQUIRE_ISA_VAR: &str = "MTRO_REQUIRE_ISA";

/// An instruction set some kernel tests need.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// AMX tiles (AMX-TILE + AMX-BF16, with Linux's tile permission).
    Amx,
    /// AVX-512 Foundation.
    Avx512,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512F with AVX512-VNNI (`vpdpbusd` zmm).
    Avx512Vnni,
    /// AVX-VNNI (`vpdpbusd` ymm).
    AvxVnni,
    /// The aarch64 dotprod extension (`sdot`).
    Dotprod,
}

impl Isa {
    /// Every x86 instruction set, as `all` names them.
    pub const ALL: [Isa; 5] = [
        Isa::Amx,
        Isa::Avx512,
        Isa::Avx2,
        Isa::Avx512Vnni,
        Isa::AvxVnni,
    ];

    /// Every name [`parse_required`] accepts besides `all`.
    const NAMED: [Isa; 6] = [
        Isa::Amx,
        Isa::Avx512,
        Isa::Avx2,
        Isa::Avx512Vnni,
        Isa::AvxVnni,
        Isa::Dotprod,
    ];

    /// The name used in [`REQUIRE_ISA_VAR`] (`amx`, `avx512`, `avx2`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Isa::Amx => "amx",
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Avx512Vnni => "avx512vnni",
            Isa::AvxVnni => "avxvnni",
            Isa::Dotprod => "dotprod",
        }
    }

    /// The instruction set `kernel` cannot run without; `None` for the
    /// portable kernels, which run everywhere.
    pub fn of_kernel(kernel: Kernel) -> Option<Isa> {
        match kernel {
            Kernel::F32AmxSplit | Kernel::Bf16Amx | Kernel::Int8Amx => Some(Isa::Amx),
            Kernel::F32Avx512 | Kernel::Bf16Avx512 => Some(Isa::Avx512),
            Kernel::F32Avx2 | Kernel::Bf16Avx2 | Kernel::Int8Avx2 => Some(Isa::Avx2),
            Kernel::Int8Avx512Vnni => Some(Isa::Avx512Vnni),
            Kernel::Int8AvxVnni => Some(Isa::AvxVnni),
            Kernel::Int8Neon => Some(Isa::Dotprod),
            Kernel::F32Portable | Kernel::Bf16Portable | Kernel::Int8Portable => None,
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Parses a [`REQUIRE_ISA_VAR`] value; `Err` names the unknown entry and
/// the accepted ones.
pub fn parse_required(value: &str) -> Result<Vec<Isa>, String> {
    let mut out = Vec::new();
    for entry in value.split(',').map(str::trim).filter(|e| !e.is_empty()) {
        let entry = entry.to_ascii_lowercase();
        let isas: Vec<Isa> = if entry == "all" {
            Isa::ALL.to_vec()
        } else {
            match Isa::NAMED.into_iter().find(|i| i.name() == entry) {
                Some(i) => vec![i],
                None => {
                    return Err(format!(
                        "{REQUIRE_ISA_VAR}: unknown instruction set {entry:?} in {value:?}; \
                         expected a comma-separated list of amx, avx512, avx2, avx512vnni, \
                         avxvnni, dotprod, or all"
                    ))
                }
            }
        };
        for i in isas {
            if !out.contains(&i) {
                out.push(i);
            }
        }
    }
    Ok(out)
}

/// What a skip site does for `isa` given the variable's value (`None`:
/// unset): `Ok(message)` to print and skip, `Err(message)` to fail with.
pub fn decide(
    required: Option<&str>,
    isa: Isa,
    what: &str,
    reason: &str,
) -> Result<String, String> {
    let required = parse_required(required.unwrap_or(""))?;
    if required.contains(&isa) {
        Err(format!(
            "{what} needs {isa}, which is not usable here ({reason}), and \
             {REQUIRE_ISA_VAR} requires {isa}: this machine cannot run the test it was meant to"
        ))
    } else {
        Ok(format!("SKIPPED {what}: {reason}"))
    }
}

/// The one skip site of every kernel test: called where a test finds that
/// `isa` is not usable. Prints `SKIPPED <what>: <reason>` and returns, or
/// panics when [`REQUIRE_ISA_VAR`] lists `isa` (or has an unknown entry).
pub fn skip_or_fail(isa: Isa, what: &str, reason: impl fmt::Display) {
    let value = std::env::var(REQUIRE_ISA_VAR).ok();
    match decide(value.as_deref(), isa, what, &reason.to_string()) {
        Ok(message) => eprintln!("{message}"),
        Err(message) => panic!("{message}"),
    }
}

/// [`skip_or_fail`] for a kernel the CPU cannot run; the portable kernels
/// run everywhere, so skipping one always fails.
pub fn skip_kernel_or_fail(kernel: Kernel, what: &str, reason: impl fmt::Display) {
    match Isa::of_kernel(kernel) {
        Some(isa) => skip_or_fail(isa, what, reason),
        None => panic!("{what}: the portable kernel {kernel} must run everywhere ({reason})"),
    }
}

/// The kernels of `precision` this CPU runs, in [`Kernel::ALL`]'s order;
/// every other one goes through [`skip_kernel_or_fail`] as `<kernel>
/// <what>`. The precision's portable kernel is always among them.
pub fn runnable_kernels(precision: Precision, what: &str) -> Vec<Kernel> {
    let mut v = Vec::new();
    for k in Kernel::ALL
        .into_iter()
        .filter(|k| k.precision() == precision)
    {
        match crate::cpu_features().supports(k) {
            Ok(()) => v.push(k),
            Err(reason) => skip_kernel_or_fail(k, &format!("{k} {what}"), reason),
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_parse_with_case_spaces_repeats_and_all() {
        assert_eq!(parse_required("").unwrap(), vec![]);
        assert_eq!(parse_required(" , ").unwrap(), vec![]);
        assert_eq!(parse_required("avx2").unwrap(), vec![Isa::Avx2]);
        assert_eq!(
            parse_required("AMX, avx512 ,amx").unwrap(),
            vec![Isa::Amx, Isa::Avx512]
        );
        assert_eq!(parse_required("all").unwrap(), Isa::ALL.to_vec());
        let e = parse_required("amx,sse4").unwrap_err();
        assert!(
            e.contains("MTRO_REQUIRE_ISA") && e.contains("\"sse4\"") && e.contains("avx512"),
            "{e}"
        );
    }

    #[test]
    fn a_required_set_fails_and_any_other_skips() {
        let skip = decide(None, Isa::Amx, "bf16 AMX test", "no AMX").unwrap();
        assert_eq!(skip, "SKIPPED bf16 AMX test: no AMX");
        assert!(decide(Some("avx512,avx2"), Isa::Amx, "t", "r").is_ok());
        let fail = decide(Some("avx2, amx"), Isa::Amx, "bf16 AMX test", "no AMX").unwrap_err();
        assert!(
            fail.contains("bf16 AMX test")
                && fail.contains("no AMX")
                && fail.contains("requires amx"),
            "{fail}"
        );
        assert!(decide(Some("all"), Isa::Avx2, "t", "r").is_err());
        // A typo must not silently require nothing.
        assert!(decide(Some("amx512"), Isa::Avx2, "t", "r").is_err());
    }

    #[test]
    fn kernels_map_to_the_set_they_need() {
        assert_eq!(Isa::of_kernel(Kernel::F32AmxSplit), Some(Isa::Amx));
        assert_eq!(Isa::of_kernel(Kernel::Bf16Amx), Some(Isa::Amx));
        assert_eq!(Isa::of_kernel(Kernel::F32Avx512), Some(Isa::Avx512));
        assert_eq!(Isa::of_kernel(Kernel::Bf16Avx2), Some(Isa::Avx2));
        assert_eq!(Isa::of_kernel(Kernel::F32Portable), None);
        assert_eq!(Isa::of_kernel(Kernel::Bf16Portable), None);
        assert_eq!(Isa::of_kernel(Kernel::Int8Amx), Some(Isa::Amx));
        assert_eq!(Isa::of_kernel(Kernel::Int8AvxVnni), Some(Isa::AvxVnni));
        assert_eq!(Isa::of_kernel(Kernel::Int8Neon), Some(Isa::Dotprod));
        assert_eq!(Isa::of_kernel(Kernel::Int8Portable), None);
        assert_eq!(parse_required("dotprod").unwrap(), vec![Isa::Dotprod]);
    }

    #[test]
    #[should_panic(expected = "must run everywhere")]
    fn skipping_a_portable_kernel_fails() {
        skip_kernel_or_fail(Kernel::F32Portable, "t", "r");
    }
}

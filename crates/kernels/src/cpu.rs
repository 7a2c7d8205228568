//! Run-time CPU feature detection and the choice of kernel per precision.

use std::fmt;
use std::sync::OnceLock;

use crate::kind::{Kernel, Precision};

/// What this process found on the CPU it runs on, and which kernel each
/// [`Precision`] uses by default.
///
/// Detection happens once per process (the first call of [`cpu_features`]);
/// that first call also asks the kernel for AMX tile permission when the CPU
/// has AMX, because tiles are unusable without it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuFeatures {
    /// AVX2 and FMA, usable (the OS saves ymm state).
    pub avx2_fma: bool,
    /// AVX-512 Foundation, usable (the OS saves zmm state).
    pub avx512f: bool,
    /// AVX512-BF16 (`vdpbf16ps`), reported for information: no kernel needs it,
    /// because on this CPU family it is no faster than f32 FMA.
    pub avx512_bf16: bool,
    /// CPUID reports AMX-TILE and AMX-BF16.
    pub amx_bf16: bool,
    /// Linux granted this process the AMX tile data state
    /// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` succeeded).
    pub amx_permitted: bool,
    /// Default kernel for [`Precision::F32`].
    pub f32_kernel: Kernel,
    /// Default kernel for [`Precision::Bf16`].
    pub bf16_kernel: Kernel,
}

impl CpuFeatures {
    /// The default kernel for `precision` on this CPU.
    pub fn kernel_for(&self, precision: Precision) -> Kernel {
        match precision {
            Precision::F32 => self.f32_kernel,
            Precision::Bf16 => self.bf16_kernel,
        }
    }

    /// Whether `kernel` can run here; `Err` carries the reason it cannot.
    pub fn supports(&self, kernel: Kernel) -> Result<(), &'static str> {
        match kernel {
            Kernel::F32Portable | Kernel::Bf16Portable => Ok(()),
            Kernel::F32Avx2 | Kernel::Bf16Avx2 => {
                if self.avx2_fma {
                    Ok(())
                } else {
                    Err("the CPU (or the OS) does not provide AVX2 and FMA")
                }
            }
            Kernel::F32Avx512 | Kernel::Bf16Avx512 => {
                if self.avx512f {
                    Ok(())
                } else {
                    Err("the CPU (or the OS) does not provide AVX-512F")
                }
            }
            Kernel::Bf16Amx | Kernel::F32AmxSplit => {
                // Packing and epilogues around the tiles use AVX-512F,
                // which every AMX CPU has.
                if !self.avx512f {
                    Err("the AMX kernel also needs AVX-512F, which the CPU (or the OS) does not provide")
                } else if !self.amx_bf16 {
                    Err("the CPU does not report AMX-TILE and AMX-BF16")
                } else if !self.amx_permitted {
                    Err("the OS refused AMX tile permission (arch_prctl ARCH_REQ_XCOMP_PERM)")
                } else {
                    Ok(())
                }
            }
        }
    }
}

impl fmt::Display for CpuFeatures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "avx2_fma={} avx512f={} avx512_bf16={} amx_bf16={} amx_permitted={}; f32 -> {}, bf16 -> {}",
            self.avx2_fma,
            self.avx512f,
            self.avx512_bf16,
            self.amx_bf16,
            self.amx_permitted,
            self.f32_kernel,
            self.bf16_kernel
        )
    }
}

/// Detects the CPU's features once per process and reports which kernel each
/// precision uses.
///
/// ```
/// let f = mgdt_kernels::cpu_features();
/// println!("{f}");
/// assert_eq!(f.supports(f.f32_kernel), Ok(()));
/// ```
pub fn cpu_features() -> CpuFeatures {
    static FEATURES: OnceLock<CpuFeatures> = OnceLock::new();
    *FEATURES.get_or_init(detect)
}

fn detect() -> CpuFeatures {
    let (avx2_fma, avx512f, avx512_bf16, amx_bf16) = detect_isa();
    let amx_permitted = amx_bf16 && request_amx_permission();
    // Splitting f32 into bf16 parts makes AMX beat the FMA units even at
    // six tile products per k (`cargo bench -p mgdt-kernels`: 1.66x at
    // M = 4864, 1.14x at M = 152).
    let f32_kernel = if amx_permitted && avx512f {
        Kernel::F32AmxSplit
    } else if avx512f {
        Kernel::F32Avx512
    } else if avx2_fma {
        Kernel::F32Avx2
    } else {
        Kernel::F32Portable
    };
    let bf16_kernel = if amx_permitted && avx512f {
        Kernel::Bf16Amx
    } else if avx512f {
        Kernel::Bf16Avx512
    } else if avx2_fma {
        Kernel::Bf16Avx2
    } else {
        Kernel::Bf16Portable
    };
    CpuFeatures {
        avx2_fma,
        avx512f,
        avx512_bf16,
        amx_bf16,
        amx_permitted,
        f32_kernel,
        bf16_kernel,
    }
}

#[cfg(target_arch = "x86_64")]
fn detect_isa() -> (bool, bool, bool, bool) {
    use std::arch::x86_64::__cpuid_count;
    let avx2_fma = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
    let avx512f = std::is_x86_feature_detected!("avx512f");
    let avx512_bf16 = avx512f && std::is_x86_feature_detected!("avx512bf16");
    // CPUID leaf 7 subleaf 0, EDX: bit 22 AMX-BF16, bit 24 AMX-TILE. Read
    // directly so detection does not depend on which AMX names std knows.
    let max_leaf = __cpuid_count(0, 0).eax;
    let amx = if max_leaf >= 7 {
        let edx = __cpuid_count(7, 0).edx;
        (edx >> 22) & 1 == 1 && (edx >> 24) & 1 == 1
    } else {
        false
    };
    (avx2_fma, avx512f, avx512_bf16, amx)
}

#[cfg(not(target_arch = "x86_64"))]
fn detect_isa() -> (bool, bool, bool, bool) {
    (false, false, false, false)
}

/// Asks Linux for the AMX tile-data state component; without it the first
/// tile instruction raises SIGILL. The grant is per process.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_amx_permission() -> bool {
    const ARCH_GET_XCOMP_PERM: libc::c_long = 0x1022;
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl with these codes only reads/writes the given integer
    // argument (GET writes a u64 bitmask to the pointer we pass).
    unsafe {
        if libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        ) != 0
        {
            return false;
        }
        let mut mask: u64 = 0;
        if libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_GET_XCOMP_PERM,
            &mut mask as *mut u64,
        ) != 0
        {
            return false;
        }
        (mask >> XFEATURE_XTILEDATA) & 1 == 1
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn request_amx_permission() -> bool {
    false
}

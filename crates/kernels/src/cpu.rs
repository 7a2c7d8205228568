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
    /// CPUID reports AMX-TILE and AMX-INT8.
    pub amx_int8: bool,
    /// AVX-512 VNNI (`vpdpbusd` zmm), usable (with AVX-512F).
    pub avx512_vnni: bool,
    /// AVX-VNNI (`vpdpbusd` ymm, VEX encoded), usable (with AVX2).
    pub avx_vnni: bool,
    /// The aarch64 dotprod extension (`sdot`).
    pub dotprod: bool,
    /// Linux granted this process the AMX tile data state
    /// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` succeeded).
    pub amx_permitted: bool,
    /// Default kernel for [`Precision::F32`].
    pub f32_kernel: Kernel,
    /// Default kernel for [`Precision::Bf16`].
    pub bf16_kernel: Kernel,
    /// Default kernel for [`Precision::Int8`].
    pub int8_kernel: Kernel,
}

impl CpuFeatures {
    /// The default kernel for `precision` on this CPU.
    pub fn kernel_for(&self, precision: Precision) -> Kernel {
        match precision {
            Precision::F32 => self.f32_kernel,
            Precision::Bf16 => self.bf16_kernel,
            Precision::Int8 => self.int8_kernel,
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
            Kernel::Int8Portable => Ok(()),
            Kernel::Int8Avx2 => self
                .avx2_fma
                .then_some(())
                .ok_or("the CPU (or the OS) does not provide AVX2"),
            Kernel::Int8AvxVnni => (self.avx2_fma && self.avx_vnni)
                .then_some(())
                .ok_or("the CPU does not report AVX-VNNI"),
            Kernel::Int8Avx512Vnni => (self.avx512f && self.avx512_vnni)
                .then_some(())
                .ok_or("the CPU (or the OS) does not provide AVX-512F with AVX512-VNNI"),
            Kernel::Int8Amx => {
                if !self.amx_int8 {
                    Err("the CPU does not report AMX-TILE and AMX-INT8")
                } else if !self.amx_permitted {
                    Err("the OS refused AMX tile permission (arch_prctl ARCH_REQ_XCOMP_PERM)")
                } else if !self.avx2_fma {
                    Err("the int8 AMX kernel's packing needs AVX2")
                } else {
                    Ok(())
                }
            }
            Kernel::Int8Neon => {
                if cfg!(target_arch = "aarch64") {
                    self.dotprod
                        .then_some(())
                        .ok_or("the CPU does not report the dotprod extension (sdot)")
                } else {
                    Err("NEON sdot is an aarch64 kernel")
                }
            }
        }
    }
}

impl fmt::Display for CpuFeatures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "avx2_fma={} avx512f={} avx512_bf16={} amx_bf16={} amx_int8={} avx512_vnni={} \
             avx_vnni={} dotprod={} amx_permitted={}; f32 -> {}, bf16 -> {}, int8 -> {}",
            self.avx2_fma,
            self.avx512f,
            self.avx512_bf16,
            self.amx_bf16,
            self.amx_int8,
            self.avx512_vnni,
            self.avx_vnni,
            self.dotprod,
            self.amx_permitted,
            self.f32_kernel,
            self.bf16_kernel,
            self.int8_kernel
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
    let Isa {
        avx2_fma,
        avx512f,
        avx512_bf16,
        amx_bf16,
        amx_int8,
        avx512_vnni,
        avx_vnni,
        dotprod,
    } = detect_isa();
    let amx_permitted = (amx_bf16 || amx_int8) && request_amx_permission();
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
    let mut f = CpuFeatures {
        avx2_fma,
        avx512f,
        avx512_bf16,
        amx_bf16,
        amx_int8,
        avx512_vnni,
        avx_vnni,
        dotprod,
        amx_permitted,
        f32_kernel,
        bf16_kernel,
        int8_kernel: Kernel::Int8Portable,
    };
    // The int8 kernels in order of preference: the widest integer dot
    // product first.
    f.int8_kernel = [
        Kernel::Int8Amx,
        Kernel::Int8Avx512Vnni,
        Kernel::Int8AvxVnni,
        Kernel::Int8Avx2,
        Kernel::Int8Neon,
    ]
    .into_iter()
    .find(|&k| f.supports(k).is_ok())
    .unwrap_or(Kernel::Int8Portable);
    f
}

/// The instruction sets [`detect_isa`] found.
#[derive(Default)]
struct Isa {
    avx2_fma: bool,
    avx512f: bool,
    avx512_bf16: bool,
    amx_bf16: bool,
    amx_int8: bool,
    avx512_vnni: bool,
    avx_vnni: bool,
    dotprod: bool,
}

#[cfg(target_arch = "x86_64")]
fn detect_isa() -> Isa {
    use std::arch::x86_64::__cpuid_count;
    let avx2_fma = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
    let avx512f = std::is_x86_feature_detected!("avx512f");
    let avx512_bf16 = avx512f && std::is_x86_feature_detected!("avx512bf16");
    // CPUID leaf 7 subleaf 0, EDX: bit 22 AMX-BF16, bit 24 AMX-TILE, bit 25
    // AMX-INT8. Read directly so detection does not depend on which AMX
    // names std knows.
    let max_leaf = __cpuid_count(0, 0).eax;
    let edx = if max_leaf >= 7 {
        __cpuid_count(7, 0).edx
    } else {
        0
    };
    let tile = (edx >> 24) & 1 == 1;
    Isa {
        avx2_fma,
        avx512f,
        avx512_bf16,
        amx_bf16: tile && (edx >> 22) & 1 == 1,
        amx_int8: tile && (edx >> 25) & 1 == 1,
        avx512_vnni: avx512f && std::is_x86_feature_detected!("avx512vnni"),
        avx_vnni: avx2_fma && std::is_x86_feature_detected!("avxvnni"),
        dotprod: false,
    }
}

#[cfg(target_arch = "aarch64")]
fn detect_isa() -> Isa {
    Isa {
        dotprod: std::arch::is_aarch64_feature_detected!("dotprod"),
        ..Isa::default()
    }
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn detect_isa() -> Isa {
    Isa::default()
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

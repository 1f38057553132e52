//! Which instruction set the DEM's hot passes use: chosen once at run time, every kernel
//! giving bitwise the same results.

/// The instruction set the force pass, the kick and the neighbour test of the list build run
/// on, chosen at run time.
///
/// The portable build targets baseline x86-64 (SSE2), whose two-wide registers take the
/// contact law's eight contacts (`LANES`) four registers at a time. The same pass is also
/// compiled for AVX2 with FMA (four-wide), which is used where the CPU has it; so is the kick
/// (the integration pass over every particle). The list build's distance test has an AVX2
/// variant written with intrinsics (four candidates at a time, the same operations in the same
/// order; it picks out the same entries). All give bitwise the same results: Rust never
/// fuses a multiply and an add unless asked to, square roots and divisions are correctly
/// rounded at any width, and the order of every sum is the same, so only the register width
/// differs. (An AVX-512 variant measures no faster than AVX2 on
/// an AVX-512 host; see BENCHMARKS.md.)
///
/// The variants are ordered by width.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kernel {
    /// The build's own target (SSE2 on x86-64; whatever the target has elsewhere).
    Portable,
    /// AVX2 and FMA (x86-64-v3).
    Avx2,
}

impl Kernel {
    /// The widest kernel this CPU runs.
    pub fn detect() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Kernel::Avx2;
            }
        }
        Kernel::Portable
    }

    /// The kernel's name, as `levee bench dem` prints it.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx2 => "avx2",
        }
    }
}

impl std::str::FromStr for Kernel {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "portable" => Ok(Kernel::Portable),
            "avx2" => Ok(Kernel::Avx2),
            _ => Err(format!("unknown kernel {s:?}: expected portable or avx2")),
        }
    }
}

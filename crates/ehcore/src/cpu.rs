//! Which vector code this CPU runs. The loops are compiled for the target's baseline (x86-64:
//! SSE2) and, on x86_64, once more for AVX2 + FMA and for AVX-512F + FMA; the CPU picks at run
//! time, so one wheel is fast on every x86_64 and correct on any. Off x86_64 only the portable
//! loop exists. Every build computes the same bits (lane-wise IEEE, explicit `mul_add` only).

/// The compiled loop a group of runs takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimdPath {
    Avx512,
    Avx2,
    Portable,
}

impl SimdPath {
    pub fn name(self) -> &'static str {
        match self {
            SimdPath::Avx512 => "avx512",
            SimdPath::Avx2 => "avx2",
            SimdPath::Portable => "portable",
        }
    }
}

/// The path a loop of `lanes` lanes takes on this CPU: AVX-512 only from 8 lanes (one
/// register), so one run takes the AVX2 loop on an AVX-512 CPU.
#[inline]
pub fn simd_path(lanes: usize) -> SimdPath {
    #[cfg(target_arch = "x86_64")]
    {
        let fma = std::is_x86_feature_detected!("fma");
        if lanes >= 8 && fma && std::is_x86_feature_detected!("avx512f") {
            return SimdPath::Avx512;
        }
        if fma && std::is_x86_feature_detected!("avx2") {
            return SimdPath::Avx2;
        }
    }
    let _ = lanes;
    SimdPath::Portable
}

/// The vector features this build was compiled for everywhere (`-C target-feature` or
/// `target-cpu`), beyond which only the run-time chosen loops go.
pub fn compiled_features() -> Vec<&'static str> {
    let mut v = Vec::new();
    macro_rules! push_enabled {
        ($($f:tt),*) => {
            $(if cfg!(target_feature = $f) {
                v.push($f);
            })*
        };
    }
    push_enabled!(
        "sse", "sse2", "sse3", "ssse3", "sse4.1", "sse4.2", "popcnt", "avx", "avx2", "fma", "bmi1",
        "bmi2", "f16c", "avx512f", "avx512dq", "avx512vl", "neon"
    );
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_run_never_takes_the_wide_loop() {
        assert_ne!(simd_path(1), SimdPath::Avx512);
    }

    #[test]
    fn a_baseline_build_names_no_avx() {
        // the release builds (wheels and `cargo build`) use the target's baseline; a build with
        // `-C target-cpu=native` would list AVX here and not run on an older CPU
        let f = compiled_features();
        if cfg!(not(target_feature = "avx")) {
            assert!(!f.contains(&"avx") && !f.contains(&"avx2"));
        }
        #[cfg(target_arch = "x86_64")]
        assert!(f.contains(&"sse2"));
    }
}

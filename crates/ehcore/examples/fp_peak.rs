//! The machine's scalar floating-point throughput, the floor under one run's time per step
//! (benches/fp_floor.py): twelve independent chains of `vmulsd` / `vaddsd` (x86-64 with AVX),
//! so the result is the arithmetic ports' rate, not a latency. Prints scalar FP instructions
//! per ns for multiplies, adds, and an even mix (a step's mix is about half each).

#[cfg(target_arch = "x86_64")]
mod peak {
    use std::arch::asm;
    use std::time::Instant;

    const ITERS: u64 = 100_000_000;

    macro_rules! rate {
        ($($ins:expr),+) => {{
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let n = ITERS;
                let t = Instant::now();
                // SAFETY: only the named xmm registers and the counter are touched
                unsafe {
                    asm!(
                        "vxorpd xmm0, xmm0, xmm0", "vxorpd xmm1, xmm1, xmm1",
                        "vxorpd xmm2, xmm2, xmm2", "vxorpd xmm3, xmm3, xmm3",
                        "vxorpd xmm4, xmm4, xmm4", "vxorpd xmm5, xmm5, xmm5",
                        "vxorpd xmm6, xmm6, xmm6", "vxorpd xmm7, xmm7, xmm7",
                        "vxorpd xmm8, xmm8, xmm8", "vxorpd xmm9, xmm9, xmm9",
                        "vxorpd xmm10, xmm10, xmm10", "vxorpd xmm11, xmm11, xmm11",
                        "vxorpd xmm15, xmm15, xmm15",
                        "2:", $($ins),+, "dec {n}", "jnz 2b",
                        n = inout(reg) n => _,
                        out("xmm0") _, out("xmm1") _, out("xmm2") _, out("xmm3") _,
                        out("xmm4") _, out("xmm5") _, out("xmm6") _, out("xmm7") _,
                        out("xmm8") _, out("xmm9") _, out("xmm10") _, out("xmm11") _,
                        out("xmm15") _,
                    );
                }
                best = best.min(t.elapsed().as_secs_f64());
            }
            12.0 * ITERS as f64 / best / 1e9
        }};
    }

    pub fn main() {
        if !std::is_x86_feature_detected!("avx") {
            println!("no AVX: not measured");
            return;
        }
        let mul = rate!(
            "vmulsd xmm0, xmm0, xmm15",
            "vmulsd xmm1, xmm1, xmm15",
            "vmulsd xmm2, xmm2, xmm15",
            "vmulsd xmm3, xmm3, xmm15",
            "vmulsd xmm4, xmm4, xmm15",
            "vmulsd xmm5, xmm5, xmm15",
            "vmulsd xmm6, xmm6, xmm15",
            "vmulsd xmm7, xmm7, xmm15",
            "vmulsd xmm8, xmm8, xmm15",
            "vmulsd xmm9, xmm9, xmm15",
            "vmulsd xmm10, xmm10, xmm15",
            "vmulsd xmm11, xmm11, xmm15"
        );
        let add = rate!(
            "vaddsd xmm0, xmm0, xmm15",
            "vaddsd xmm1, xmm1, xmm15",
            "vaddsd xmm2, xmm2, xmm15",
            "vaddsd xmm3, xmm3, xmm15",
            "vaddsd xmm4, xmm4, xmm15",
            "vaddsd xmm5, xmm5, xmm15",
            "vaddsd xmm6, xmm6, xmm15",
            "vaddsd xmm7, xmm7, xmm15",
            "vaddsd xmm8, xmm8, xmm15",
            "vaddsd xmm9, xmm9, xmm15",
            "vaddsd xmm10, xmm10, xmm15",
            "vaddsd xmm11, xmm11, xmm15"
        );
        let mix = rate!(
            "vmulsd xmm0, xmm0, xmm15",
            "vaddsd xmm1, xmm1, xmm15",
            "vmulsd xmm2, xmm2, xmm15",
            "vaddsd xmm3, xmm3, xmm15",
            "vmulsd xmm4, xmm4, xmm15",
            "vaddsd xmm5, xmm5, xmm15",
            "vmulsd xmm6, xmm6, xmm15",
            "vaddsd xmm7, xmm7, xmm15",
            "vmulsd xmm8, xmm8, xmm15",
            "vaddsd xmm9, xmm9, xmm15",
            "vmulsd xmm10, xmm10, xmm15",
            "vaddsd xmm11, xmm11, xmm15"
        );
        println!("mul {mul:.2} add {add:.2} mix {mix:.2} scalar FP instructions per ns");
    }
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    peak::main();
    #[cfg(not(target_arch = "x86_64"))]
    println!("x86-64 only: not measured");
}

//! A GPU's f32 peak, so that kernel figures on a GPU read as a share of what the chip can do
//! (a CPU baseline says little there). Figures are the vendors' datasheet FP32 throughput
//! (FMA on the CUDA cores, boost clock, no tensor cores), GFLOP/s; `bench --peak-gflops`
//! gives any other adapter's.

/// (case-insensitive substring of the adapter name, f32 peak GFLOP/s). The first match wins,
/// so a variant's name comes before its family's ("H100 PCIe" before "H100", "A100" before
/// "A10", "L40S" before "L4").
const F32_PEAKS: &[(&str, f64)] = &[
    ("H100 PCIe", 51_200.0),
    ("H100 NVL", 60_000.0),
    ("H100", 66_900.0),
    ("H200", 66_900.0),
    ("A100", 19_500.0),
    ("L40S", 91_600.0),
    ("L40", 90_500.0),
    ("L4", 30_300.0),
    ("A10", 31_200.0),
    ("RTX 4090", 82_600.0),
    ("RTX 3090", 35_600.0),
    ("V100", 15_700.0),
    ("T4", 8_100.0),
];

/// The f32 peak (GFLOP/s) of the adapter named `adapter`, if the table knows it.
pub fn f32_peak_gflops(adapter: &str) -> Option<f64> {
    let name = adapter.to_ascii_lowercase();
    F32_PEAKS
        .iter()
        .find(|(key, _)| name.contains(&key.to_ascii_lowercase()))
        .map(|&(_, gflops)| gflops)
}

#[cfg(test)]
mod tests {
    use super::f32_peak_gflops;

    #[test]
    fn variants_match_before_their_family() {
        assert_eq!(f32_peak_gflops("NVIDIA H100 PCIe"), Some(51_200.0));
        assert_eq!(f32_peak_gflops("NVIDIA H100 80GB HBM3"), Some(66_900.0));
        assert_eq!(f32_peak_gflops("NVIDIA A100-SXM4-80GB"), Some(19_500.0));
        assert_eq!(f32_peak_gflops("NVIDIA A10G"), Some(31_200.0));
        assert_eq!(f32_peak_gflops("NVIDIA L40S"), Some(91_600.0));
        assert_eq!(f32_peak_gflops("NVIDIA L4"), Some(30_300.0));
        assert_eq!(f32_peak_gflops("llvmpipe (LLVM 15.0.6, 256 bits)"), None);
    }
}

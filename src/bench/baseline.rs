//! The CPU product the matmul and conv benchmarks compare with in the same run: OpenBLAS's
//! sgemm with the `blas` feature (build.rs links the system library), matrixmultiply without.

/// Row-major `c = a b` (`b` stored [N, K] when `trans_b`).
#[cfg(feature = "blas")]
pub(super) fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    trans_b: bool,
    c: &mut [f32],
) {
    use cblas_sys::{cblas_sgemm, CBLAS_LAYOUT, CBLAS_TRANSPOSE};
    let (tb, ldb) = if trans_b {
        (CBLAS_TRANSPOSE::CblasTrans, k)
    } else {
        (CBLAS_TRANSPOSE::CblasNoTrans, n)
    };
    // SAFETY: the slices hold m*k, k*n and m*n elements with the leading dims given.
    unsafe {
        cblas_sgemm(
            CBLAS_LAYOUT::CblasRowMajor,
            CBLAS_TRANSPOSE::CblasNoTrans,
            tb,
            m as i32,
            n as i32,
            k as i32,
            1.0,
            a.as_ptr(),
            k as i32,
            b.as_ptr(),
            ldb as i32,
            0.0,
            c.as_mut_ptr(),
            n as i32,
        );
    }
}

#[cfg(not(feature = "blas"))]
pub(super) fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    trans_b: bool,
    c: &mut [f32],
) {
    let (rsb, csb) = if trans_b {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    // SAFETY: the strides describe a, b and c within their m*k, k*n and m*n elements.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            k as isize,
            1,
            b.as_ptr(),
            rsb,
            csb,
            0.0,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

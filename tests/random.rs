mod common;

use ardup_gpu::graph::run_op;
use ardup_gpu::ops::random::{
    binding_chunks, box_muller, philox4x32_10, stream_block, stream_normals, stream_words,
    RandomBits, RandomNormal,
};
use ardup_gpu::ops::Op;
use ardup_gpu::tensor::{DType, Tensor};
use common::{check_op, dtypes, gpu, Rng};

/// The tensor's stored words, read as bytes (host tensors hold f32, exact only below 2^24).
fn raw_words(t: &Tensor) -> Vec<u32> {
    let bytes = gpu()
        .read_buffer(t.buffer(), t.offset(), t.desc.bytes())
        .expect("readback");
    bytemuck::pod_collect_to_vec(&bytes)
}

fn gpu_bits(seed: u64, offset: u64, start: u64, n: usize) -> Vec<u32> {
    let op = RandomBits {
        shape: vec![n],
        seed,
        offset,
        start,
    };
    let out = run_op(gpu(), op, &[]).expect("random_bits");
    raw_words(&out[0])
}

fn gpu_normals(op: RandomNormal) -> Vec<u32> {
    let out = run_op(gpu(), op, &[]).expect("random_normal");
    raw_words(&out[0])
}

fn normals_f32(seed: u64, offset: u64, n: usize) -> Vec<f32> {
    let words = gpu_normals(RandomNormal::new([n], DType::F32, seed, offset));
    words.into_iter().map(f32::from_bits).collect()
}

#[test]
fn cpu_philox_matches_random123_known_answers() {
    // Random123 tests/kat_vectors, the three "philox4x32 10" lines: counter, key, result.
    let kat: [([u32; 4], [u32; 2], [u32; 4]); 3] = [
        (
            [0; 4],
            [0; 2],
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8],
        ),
        (
            [u32::MAX; 4],
            [u32::MAX; 2],
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd],
        ),
        (
            [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
            [0xa4093822, 0x299f31d0],
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1],
        ),
    ];
    for (ctr, key, want) in kat {
        assert_eq!(
            philox4x32_10(ctr, key),
            want,
            "counter {ctr:x?} key {key:x?}"
        );
    }
    // The documented mapping: key = seed halves, counter = (block halves, offset halves).
    let seed = 0x299f31d0_a4093822;
    let offset = 0x03707344_13198a2e;
    let block = 0x85a308d3_243f6a88;
    assert_eq!(stream_block(seed, offset, block), kat[2].2);
}

#[test]
fn gpu_philox_words_are_bit_exact() {
    // Seeds and offsets with both halves set, unaligned starts, odd and size-1 counts, and a
    // start whose block index carries from the low counter word into the high one mid-dispatch.
    let carry_start = 4 * (u32::MAX as u64 - 2) + 1;
    let cases: &[(u64, u64, u64, usize)] = &[
        (0, 0, 0, 4),
        (1, 0, 0, 1),
        (0xDEAD_BEEF_0123_4567, 0xFFFF_FFFF_0000_0001, 0, 4099),
        (42, 7, 3, 1001),
        (42, 7, 6, 2),
        (9, u64::MAX, carry_start, 37),
        (5, 3, 8, 65_539),
    ];
    for &(seed, offset, start, n) in cases {
        let got = gpu_bits(seed, offset, start, n);
        let want = stream_words(seed, offset, start, n);
        let bad = got.iter().zip(&want).position(|(g, w)| g != w);
        assert!(
            bad.is_none(),
            "seed {seed:#x} offset {offset:#x} start {start} n {n}: word {bad:?} got {:#x} want {:#x}",
            got[bad.unwrap_or(0)],
            want[bad.unwrap_or(0)]
        );
    }
    // The all-zero Random123 vector, through the GPU's 16-bit-split mulhi.
    assert_eq!(
        gpu_bits(0, 0, 0, 4),
        [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
    );
}

#[test]
fn normals_match_cpu_box_muller_on_odd_shapes() {
    let mut rng = Rng::new(11);
    let shapes: Vec<Vec<usize>> = vec![
        vec![1],
        vec![3],
        vec![2, 1, 5],
        vec![rng.range(1, 9), 1, rng.range(1, 17), rng.range(1, 33)],
        vec![rng.range(1000, 5000)],
    ];
    for dtype in dtypes() {
        for shape in &shapes {
            // f32: identical words; GPU log/sqrt/sin/cos differ from libm in absolute terms
            // (log near 1 and sin/cos near their zeros are specified by absolute error), so
            // |z| < 5.8 values differ by up to 5e-6 on lavapipe; 3e-5 leaves room for other
            // drivers. f16: the output is then rounded to f16 (relative 2^-11).
            let (atol, rtol) = match dtype {
                DType::F16 => (1e-3, 1e-3),
                _ => (3e-5, 1e-5),
            };
            let mut op = RandomNormal::new(shape.clone(), dtype, rng.next_u64(), rng.next_u64());
            check_op(op.clone(), &[], dtype, atol, rtol, &format!("{shape:?}"));
            op.start = rng.next_u64() % 1000;
            check_op(
                op,
                &[],
                dtype,
                atol,
                rtol,
                &format!("{shape:?} unaligned start"),
            );
        }
    }
}

#[test]
fn same_seed_and_offset_repeat_and_start_continues_the_stream() {
    let op = RandomNormal::new([1003], DType::F32, 77, 5);
    assert_eq!(gpu_normals(op.clone()), gpu_normals(op.clone()));

    let whole = gpu_bits(77, 5, 0, 1003 + 501);
    let head = gpu_bits(77, 5, 0, 1003);
    let tail = gpu_bits(77, 5, 1003, 501);
    assert_eq!(&whole[..1003], &head[..]);
    assert_eq!(&whole[1003..], &tail[..]);

    // Normals of a continued stream equal the matching elements of one long draw (same math on
    // the same words; tolerance only for a driver compiling the two entry points differently).
    let long: Vec<f32> = normals_f32(77, 5, 1504);
    let mut cont = RandomNormal::new([501], DType::F32, 77, 5);
    cont.start = 1003;
    let cont: Vec<f32> = gpu_normals(cont).into_iter().map(f32::from_bits).collect();
    for (i, (a, b)) in long[1003..].iter().zip(&cont).enumerate() {
        assert!((a - b).abs() <= 1e-6, "element {i}: {a} vs {b}");
    }

    assert_ne!(
        gpu_bits(77, 5, 0, 64),
        gpu_bits(78, 5, 0, 64),
        "seed must matter"
    );
    assert_ne!(
        gpu_bits(77, 5, 0, 64),
        gpu_bits(77, 6, 0, 64),
        "offset must matter"
    );
}

fn mean_var(x: &[f32]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, var)
}

fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let (ma, va) = mean_var(a);
    let (mb, vb) = mean_var(b);
    let cov = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - ma) * (y as f64 - mb))
        .sum::<f64>()
        / a.len() as f64;
    cov / (va * vb).sqrt()
}

#[test]
fn a_million_normals_look_standard_and_independent() {
    let n = (1 << 20) + 3;
    let x = normals_f32(2024, 0, n);
    let y = normals_f32(2024, 1, n);
    let nf = n as f64;
    // 5-sigma bounds: sd(mean) = 1/sqrt(n), sd(var) = sqrt(2/n), sd(corr) = 1/sqrt(n), and
    // sd(fraction within 1 sigma) = sqrt(p (1 - p) / n) with p = 0.682689.
    let (mean, var) = mean_var(&x);
    assert!(mean.abs() < 5.0 / nf.sqrt(), "mean {mean}");
    assert!(
        (var - 1.0).abs() < 5.0 * (2.0 / nf).sqrt(),
        "variance {var}"
    );
    let p = 0.682_689_5;
    let inside = x.iter().filter(|v| v.abs() < 1.0).count() as f64 / nf;
    assert!(
        (inside - p).abs() < 5.0 * (p * (1.0 - p) / nf).sqrt(),
        "fraction within 1 sigma {inside}"
    );
    let bound = 5.0 / nf.sqrt();
    // Lags 1..4 cover pairs inside one Philox block (cos/sin partners) and across blocks.
    for lag in 1..=4 {
        let c = correlation(&x[..n - lag], &x[lag..]);
        assert!(c.abs() < bound, "lag-{lag} correlation {c}");
    }
    let c = correlation(&x, &y);
    assert!(c.abs() < bound, "offset 0 vs offset 1 correlation {c}");
    // Squares catch dependence that linear correlation misses: a cos/sin pair shares r, and
    // only exact Box-Muller makes the two independent; a radius reused across pairs shows at
    // lag 2.
    let sq: Vec<f32> = x.iter().map(|z| z * z).collect();
    for lag in 1..=2 {
        let c2 = correlation(&sq[..n - lag], &sq[lag..]);
        assert!(c2.abs() < bound, "lag-{lag} correlation of squares {c2}");
    }
}

#[test]
fn box_muller_cpu_is_finite_at_the_extremes() {
    for w in [[0, 0, 0, 0], [u32::MAX; 4], [0, u32::MAX, u32::MAX, 0]] {
        let z = box_muller(w);
        assert!(
            z.iter().all(|v| v.is_finite() && v.abs() < 6.0),
            "{w:x?} -> {z:?}"
        );
    }
    let z = stream_normals(1, 2, 0, 8);
    assert!(z.iter().all(|v| v.is_finite()));
}

#[test]
fn bad_random_ops_give_errors() {
    let g = gpu();
    let x = Tensor::upload(g, &ardup_gpu::tensor::HostTensor::zeros([4]), DType::F32).unwrap();
    let err = run_op(g, RandomNormal::new([4], DType::F32, 0, 0), &[&x]).unwrap_err();
    assert!(err.to_string().contains("random_normal"), "{err}");
    assert!(err.to_string().contains("expects 0 inputs, got 1"), "{err}");
    let err = RandomNormal::new([4], DType::U32, 0, 0)
        .infer(&[])
        .unwrap_err();
    assert!(err.to_string().contains("found u32"), "{err}");
    let mut late = RandomNormal::new([8], DType::F32, 0, 0);
    late.start = u64::MAX - 3;
    assert!(
        late.infer(&[]).is_err(),
        "a stream past u64 must be refused"
    );
}

#[test]
fn binding_chunks_cover_everything_within_the_limit() {
    assert_eq!(binding_chunks(10, 4, 1 << 20, 256), vec![(0, 10)]);
    let chunks = binding_chunks(1000, 4, 1000, 256);
    // 1000 bytes round down to 768 = 192 f32 per chunk.
    assert_eq!(chunks[0], (0, 192));
    assert_eq!(chunks.last(), Some(&(960, 40)));
    let mut next = 0;
    for &(first, count) in &chunks {
        assert_eq!(first, next);
        assert!(count * 4 <= 1000 && count % 4 == 0 || first + count == 1000);
        next = first + count;
    }
    assert_eq!(next, 1000);
    let half = binding_chunks(1001, 2, 512, 256);
    assert!(half.iter().all(|&(f, c)| f % 8 == 0 && c <= 256));
}

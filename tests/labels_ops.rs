mod common;

use ardup_gpu::graph::run_op;
use ardup_gpu::ops::ccl::Ccl;
use ardup_gpu::ops::flow::{PatchTrack, Pyramid};
use ardup_gpu::ops::pick_snap::PickSnap;
use ardup_gpu::ops::region_match::{RegionMatch, TABLE_COLS};
use ardup_gpu::ops::turn_match::{TurnMatch, MAX_SIDE};
use ardup_gpu::ops::{self, Op};
use ardup_gpu::tensor::{DType, HostTensor, Tensor, TensorDesc};
use common::{check_op, dtypes, gpu, Rng};

fn random_mask(rng: &mut Rng, b: usize, h: usize, w: usize, density: u64) -> HostTensor {
    HostTensor::from_fn([b, 1, h, w], |_| {
        (rng.next_u64() % 100 < density) as u32 as f32
    })
}

// Labels are integers from a deterministic rule (1 + smallest pixel index), so GPU and CPU must
// agree exactly: tolerance 0. Sizes include 1x1, single rows/columns and odd sizes.
#[test]
fn ccl_matches_cpu_on_random_masks() {
    let mut rng = Rng::new(11);
    let shapes = [
        (1, 1, 1),
        (1, 1, 37),
        (2, 29, 1),
        (1, 17, 23),
        (3, 40, 33),
        (1, 64, 64),
    ];
    for dtype in dtypes() {
        for &(b, h, w) in &shapes {
            for density in [30, 55, 70] {
                let m = random_mask(&mut rng, b, h, w, density);
                check_op(
                    Ccl::mask(),
                    &[m],
                    dtype,
                    0.0,
                    0.0,
                    &format!("mask {b}x{h}x{w} d{density}"),
                );
            }
        }
    }
}

// Colour mode: channels quantised to multiples of 0.25 (exact in f16) with threshold 0.3, so
// joins depend only on which level neighbours share; exact agreement again.
#[test]
fn ccl_colour_regions_match_cpu() {
    let mut rng = Rng::new(12);
    for dtype in dtypes() {
        for _ in 0..4 {
            let (h, w) = (rng.range(1, 45), rng.range(1, 45));
            let img = HostTensor::from_fn([1, 3, h, w], |_| (rng.next_u64() % 3) as f32 * 0.25);
            let op = Ccl {
                thresh: 0.3,
                skip_zero: false,
            };
            check_op(op, &[img], dtype, 0.0, 0.0, &format!("colour {h}x{w}"));
        }
    }
}

// Averages of 1-4 values: f32 differs only by summation rounding (1e-6); f16 storage rounds
// each level to 2^-11 relative, and values are in [0, 1], so 2e-3 absolute.
#[test]
fn pyramid_matches_cpu_on_odd_sizes() {
    let mut rng = Rng::new(13);
    for dtype in dtypes() {
        for &(t, h, w, l) in &[(1, 1, 1, 1), (2, 7, 5, 3), (3, 33, 17, 4)] {
            let x = HostTensor::from_fn([t, 3, h, w], |_| (rng.next_u64() % 1000) as f32 / 1000.0);
            let atol = if dtype == DType::F32 { 1e-6 } else { 2e-3 };
            check_op(
                Pyramid { levels: l },
                &[x],
                dtype,
                atol,
                0.0,
                &format!("{t}x{h}x{w} L{l}"),
            );
        }
    }
}

/// A smooth texture with structure at several scales, sampled at (x, y).
fn texture(x: f32, y: f32, c: usize) -> f32 {
    let c = c as f32;
    0.5 + 0.2 * (0.31 * x + 0.17 * y + c).sin()
        + 0.15 * (0.23 * x - 0.41 * y + 2.0 * c).cos()
        + 0.1 * (0.53 * x + 0.11 * y - c).sin()
}

/// Frames [T, 3, H, W] where frame f shows the texture moved by `motion(f, x, y)`: pixel (x, y)
/// of frame f shows frame 0's point `inverse(f, x, y)`.
fn frames(
    t: usize,
    h: usize,
    w: usize,
    inverse: impl Fn(usize, f32, f32) -> (f32, f32),
) -> HostTensor {
    HostTensor::from_fn([t, 3, h, w], |k| {
        let (x, r) = (k % w, k / w);
        let (y, r) = (r % h, r / h);
        let (c, f) = (r % 3, r / 3);
        let (sx, sy) = inverse(f, x as f32, y as f32);
        texture(sx, sy, c)
    })
}

fn track(frames: &HostTensor, points: &[[f32; 2]]) -> (HostTensor, HostTensor) {
    let g = gpu();
    let [t, c, h, w] = [
        frames.shape[0],
        frames.shape[1],
        frames.shape[2],
        frames.shape[3],
    ];
    let op = PatchTrack::new(t, c, h, w);
    let f = Tensor::upload(g, frames, DType::F32).unwrap();
    let pyr = run_op(g, Pyramid { levels: op.levels }, &[&f])
        .unwrap()
        .remove(0);
    let pts: Vec<f32> = points.iter().flatten().copied().collect();
    let p = Tensor::upload(
        g,
        &HostTensor::new([points.len(), 2], pts).unwrap(),
        DType::F32,
    )
    .unwrap();
    let outs = run_op(g, op, &[&pyr, &p]).unwrap();
    (outs[0].download(g).unwrap(), outs[1].download(g).unwrap())
}

fn interior_grid(h: usize, w: usize, margin: usize, step: usize) -> Vec<[f32; 2]> {
    let mut v = Vec::new();
    for y in (margin..h - margin).step_by(step) {
        for x in (margin..w - margin).step_by(step) {
            v.push([x as f32, y as f32]);
        }
    }
    v
}

/// Mean and max position error over visible frames, and the fraction of frames visible.
fn errors(
    tr: &HostTensor,
    vis: &HostTensor,
    truth: impl Fn(usize, [f32; 2]) -> [f32; 2],
    pts: &[[f32; 2]],
) -> (f32, f32, f32) {
    let t = vis.shape[1];
    let (mut sum, mut max, mut n, mut seen) = (0.0f32, 0.0f32, 0usize, 0usize);
    for (i, p) in pts.iter().enumerate() {
        for f in 0..t {
            if vis.data[i * t + f] < 0.5 {
                continue;
            }
            seen += 1;
            let q = truth(f, *p);
            let e = ((tr.data[2 * (i * t + f)] - q[0]).powi(2)
                + (tr.data[2 * (i * t + f) + 1] - q[1]).powi(2))
            .sqrt();
            sum += e;
            max = max.max(e);
            n += 1;
        }
    }
    (
        sum / n.max(1) as f32,
        max,
        seen as f32 / (pts.len() * t) as f32,
    )
}

// Translation by (1.3, -0.7) px per frame: a sub-pixel motion the parabola fit must resolve.
// Stated accuracy (measured on lavapipe: mean 0.12 px, max 0.86 px): mean error < 0.2 px, max
// < 1.0 px (the 3x3 parabola fit is biased by up to ~0.4 px in smooth texture), >= 90 % visible.
#[test]
fn tracker_follows_subpixel_translation() {
    let (t, h, w) = (5, 48, 48);
    let v = [1.3f32, -0.7];
    let fr = frames(t, h, w, |f, x, y| {
        (x - v[0] * f as f32, y - v[1] * f as f32)
    });
    let pts = interior_grid(h, w, 10, 4);
    let (tr, vis) = track(&fr, &pts);
    let truth = |f: usize, p: [f32; 2]| [p[0] + v[0] * f as f32, p[1] + v[1] * f as f32];
    let (mean, max, seen) = errors(&tr, &vis, truth, &pts);
    assert!(
        mean < 0.2 && max < 1.0 && seen > 0.9,
        "mean {mean} max {max} visible {seen}"
    );
}

// Rotation by 2 degrees per frame about the centre: points 12 px out move ~0.4 px per frame,
// and the 3x3 patch itself turns slightly. Stated accuracy (measured: mean 0.19 px, max 1.05 px):
// mean < 0.3 px, max < 1.3 px.
#[test]
fn tracker_follows_rotation() {
    let (t, h, w) = (5, 48, 48);
    let (cx, cy) = (23.5f32, 23.5f32);
    let a = 2f32.to_radians();
    let rot = move |f: usize, x: f32, y: f32, s: f32| {
        let th = s * a * f as f32;
        let (dx, dy) = (x - cx, y - cy);
        (
            cx + dx * th.cos() - dy * th.sin(),
            cy + dx * th.sin() + dy * th.cos(),
        )
    };
    let fr = frames(t, h, w, move |f, x, y| rot(f, x, y, -1.0));
    let pts = interior_grid(h, w, 12, 4);
    let (tr, vis) = track(&fr, &pts);
    let truth = |f: usize, p: [f32; 2]| {
        let (x, y) = rot(f, p[0], p[1], 1.0);
        [x, y]
    };
    let (mean, max, seen) = errors(&tr, &vis, truth, &pts);
    assert!(
        mean < 0.3 && max < 1.3 && seen > 0.9,
        "mean {mean} max {max} visible {seen}"
    );
}

// GPU vs the CPU reference of the same algorithm on textured frames (no flat ties): positions
// within 1e-3 px (f32 rounding of costs; a near-tie flip would show as a whole-pixel jump).
#[test]
fn tracker_matches_cpu_reference() {
    let (t, h, w) = (3, 21, 19);
    let fr = frames(t, h, w, |f, x, y| (x - 0.8 * f as f32, y + 0.5 * f as f32));
    let op = PatchTrack::new(t, 3, h, w);
    let g = gpu();
    let f = Tensor::upload(g, &fr, DType::F32).unwrap();
    let pyr = run_op(g, Pyramid { levels: op.levels }, &[&f])
        .unwrap()
        .remove(0);
    let pyr_host = pyr.download(g).unwrap();
    let pts = HostTensor::new(
        [5, 2],
        vec![0.0, 0.0, 18.0, 20.0, 9.0, 10.0, 4.0, 15.0, 13.0, 3.0],
    )
    .unwrap();
    check_op(op, &[pyr_host, pts], DType::F32, 1e-3, 0.0, "patch_track");
}

// A scene whose left half stands still while the right half moves by (+1.5, -0.5) px per
// frame (odd size, 23 x 17): points on the still half keep their exact x0 position, visible (the
// unchanged-patch shortcut), moving points follow (within 0.25 px), padding (negative x) stays
// put and invisible, and the GPU agrees with the CPU reference on all of them.
#[test]
fn tracker_keeps_still_points_and_padding() {
    let (t, h, w) = (3, 17, 23);
    let moving = |x: f32| x >= 12.0;
    let fr = frames(t, h, w, |f, x, y| {
        if moving(x) {
            (x - 1.5 * f as f32, y + 0.5 * f as f32)
        } else {
            (x, y)
        }
    });
    let points = [[3.0, 4.0], [6.0, 12.0], [17.0, 8.0], [-1.0, -1.0]];
    let (tr, vis) = track(&fr, &points);
    for f in 0..t {
        for (i, p) in points.iter().enumerate().take(2) {
            let k = i * t + f;
            assert_eq!(&tr.data[2 * k..2 * k + 2], p, "still point {i} frame {f}");
            assert_eq!(vis.data[k], 1.0, "still point {i} visible in frame {f}");
        }
        let k = 2 * t + f;
        let want = [17.0 + 1.5 * f as f32, 8.0 - 0.5 * f as f32];
        let err =
            ((tr.data[2 * k] - want[0]).powi(2) + (tr.data[2 * k + 1] - want[1]).powi(2)).sqrt();
        assert!(err < 0.25, "moving point frame {f}: error {err}");
        let k = 3 * t + f;
        assert_eq!(&tr.data[2 * k..2 * k + 2], &[-1.0, -1.0]);
        assert_eq!(vis.data[k], if f == 0 { 1.0 } else { 0.0 });
    }
    let op = PatchTrack::new(t, 3, h, w);
    let g = gpu();
    let f = Tensor::upload(g, &fr, DType::F32).unwrap();
    let pyr = run_op(g, Pyramid { levels: op.levels }, &[&f])
        .unwrap()
        .remove(0);
    let pts = HostTensor::new([4, 2], points.iter().flatten().copied().collect()).unwrap();
    check_op(
        op,
        &[pyr.download(g).unwrap(), pts],
        DType::F32,
        1e-3,
        0.0,
        "still + padding",
    );
}

#[test]
fn bad_shapes_are_errors() {
    let op = PatchTrack::new(3, 3, 8, 8);
    let err = op
        .infer(&[TensorDesc::f32([10]), TensorDesc::f32([4, 2])])
        .unwrap_err();
    assert!(err.to_string().contains("patch_track"), "{err}");
    assert!(op
        .infer(&[TensorDesc::f32([op_len(&op)]), TensorDesc::f32([4, 3])])
        .is_err());
    assert!(Ccl::mask().infer(&[TensorDesc::f32([4, 4])]).is_err());
    assert!(Pyramid { levels: 0 }
        .infer(&[TensorDesc::f32([1, 3, 4, 4])])
        .is_err());
    assert!(Pyramid { levels: 2 }
        .infer(&[TensorDesc::f32([3, 4, 4])])
        .is_err());
}

fn op_len(op: &PatchTrack) -> usize {
    Pyramid { levels: op.levels }
        .infer(&[TensorDesc::f32([op.frames, op.channels, op.h, op.w])])
        .unwrap()[0]
        .shape[0]
}

/// Random flat-coloured blobs on a table colour, the blobs moved in later frames, and a region
/// table covering them: colours on multiples of 0.25 and thresh 0.1, so f16 storage rounds
/// nothing and every comparison is far from the threshold.
fn region_scene(rng: &mut Rng, t: usize, h: usize, w: usize, k: usize) -> [HostTensor; 3] {
    let q = |rng: &mut Rng| (rng.next_u64() % 5) as f32 * 0.25;
    let frames = HostTensor::from_fn([t, 3, h, w], |_| q(rng));
    let labels = HostTensor::from_fn([h, w], |_| (rng.next_u64() % (k as u64 + 1)) as f32);
    let mut table = vec![0.0f32; k * TABLE_COLS];
    for r in 0..k {
        let (x0, y0) = (rng.range(0, w - 1), rng.range(0, h - 1));
        let row = [
            x0 as f32,
            y0 as f32,
            rng.range(x0, w + 2) as f32,
            rng.range(y0, h + 2) as f32,
            q(rng),
            q(rng),
            q(rng),
            0.0,
        ];
        table[r * TABLE_COLS..(r + 1) * TABLE_COLS].copy_from_slice(&row);
    }
    [
        frames,
        labels,
        HostTensor::new([k, TABLE_COLS], table).unwrap(),
    ]
}

// Counts are small integers from exact comparisons, so GPU and CPU must agree exactly
// (tolerance 0); shapes include 1-pixel frames, boxes past the frame edge and step > 1.
#[test]
fn region_match_matches_cpu() {
    let mut rng = Rng::new(21);
    let cases = [
        (2, 1, 1, 1, 0, 1),
        (3, 9, 13, 3, 4, 1),
        (2, 17, 11, 5, 3, 2),
        (4, 20, 31, 2, 5, 3),
    ];
    for dtype in dtypes() {
        for &(t, h, w, k, radius, step) in &cases {
            let ins = region_scene(&mut rng, t, h, w, k);
            let op = RegionMatch {
                radius,
                step,
                thresh: 0.1,
                still_fraction: 0.5,
            };
            check_op(
                op,
                &ins,
                dtype,
                0.0,
                0.0,
                &format!("match {t}x{h}x{w} k{k} r{radius} s{step}"),
            );
        }
    }
}

// A 3x2 block of one colour moved by (+5, -3) in frame 1: the best displacement there is the
// true move with every pixel matched, and at zero displacement in frame 0 all pixels match.
#[test]
fn region_match_finds_a_known_move() {
    let (h, w) = (16, 20);
    let mut frames = HostTensor::from_fn([2, 3, h, w], |_| 0.25);
    let mut labels = HostTensor::from_fn([h, w], |_| 0.0);
    for (dx, dy) in [(0usize, 0usize), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1)] {
        let (x, y) = (4 + dx, 8 + dy);
        labels.data[y * w + x] = 1.0;
        for c in 0..3 {
            frames.data[c * h * w + y * w + x] = 0.75;
            frames.data[(3 + c) * h * w + (y - 3) * w + x + 5] = 0.75;
        }
    }
    let table = HostTensor::new(
        [1, TABLE_COLS],
        vec![4.0, 8.0, 7.0, 10.0, 0.75, 0.75, 0.75, 0.0],
    )
    .unwrap();
    let op = RegionMatch {
        radius: 8,
        step: 1,
        thresh: 0.05,
        still_fraction: 0.5,
    };
    let want = ops::run_cpu(&op, &[&frames, &labels, &table]).unwrap();
    let t = Tensor::upload(gpu(), &frames, DType::F32).unwrap();
    let l = Tensor::upload(gpu(), &labels, DType::F32).unwrap();
    let tb = Tensor::upload(gpu(), &table, DType::F32).unwrap();
    let got = run_op(gpu(), op, &[&t, &l, &tb]).unwrap()[0]
        .download(gpu())
        .unwrap();
    assert_eq!(got.shape, [2, 1, 3]);
    assert_eq!(got.data, want[0].data);
    let zero = (8 * op.side() + 8) as f32;
    assert_eq!(
        &got.data[..3],
        &[6.0, 6.0, zero],
        "frame 0 matches itself in place"
    );
    assert_eq!(got.data[3], 0.0, "nothing is left in place in frame 1");
    assert_eq!(got.data[4], 6.0, "every pixel found at the move");
    assert_eq!(op.displacement(got.data[5] as usize), [5, -3]);
}

// Two identical blocks; block A moves by (+12, +12) in frame 1 while twin B stays. A's best
// displacement is its move, found only where frame 1 changed: B's unchanged pixels, at the
// shorter offset (+11, +9), would win the tie otherwise. B, still in place, is not searched: its
// best is zero displacement.
#[test]
fn region_match_ignores_still_twins_and_unchanged_look_alikes() {
    let (h, w) = (20, 24);
    let mut frames = HostTensor::from_fn([2, 3, h, w], |_| 0.25);
    let mut labels = HostTensor::from_fn([h, w], |_| 0.0);
    let paint = |frames: &mut HostTensor, f: usize, x: usize, y: usize| {
        for c in 0..3 {
            frames.data[(f * 3 + c) * h * w + y * w + x] = 0.75;
        }
    };
    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
        let (ax, ay, bx, by) = (3 + dx, 3 + dy, 14 + dx, 12 + dy);
        labels.data[ay * w + ax] = 1.0;
        labels.data[by * w + bx] = 2.0;
        paint(&mut frames, 0, ax, ay);
        paint(&mut frames, 0, bx, by);
        paint(&mut frames, 1, ax + 12, ay + 12);
        paint(&mut frames, 1, bx, by);
    }
    let table = HostTensor::new(
        [2, TABLE_COLS],
        vec![
            3.0, 3.0, 5.0, 5.0, 0.0, 0.0, 0.0, 0.0, 14.0, 12.0, 16.0, 14.0, 0.0, 0.0, 0.0, 0.0,
        ],
    )
    .unwrap();
    let op = RegionMatch {
        radius: 12,
        step: 1,
        thresh: 0.05,
        still_fraction: 0.5,
    };
    for dtype in dtypes() {
        check_op(
            op,
            &[frames.clone(), labels.clone(), table.clone()],
            dtype,
            0.0,
            0.0,
            "twins",
        );
    }
    let got = ops::run_cpu(&op, &[&frames, &labels, &table]).unwrap()[0].clone();
    let zero = (12 * op.side() + 12) as f32;
    let (a1, b1) = (&got.data[6..9], &got.data[9..12]);
    assert_eq!(a1[1], 4.0);
    assert_eq!(op.displacement(a1[2] as usize), [12, 12]);
    assert_eq!(b1, &[4.0, 4.0, zero]);
}

#[test]
fn region_match_rejects_bad_shapes() {
    let op = RegionMatch {
        radius: 2,
        step: 1,
        thresh: 0.1,
        still_fraction: 0.5,
    };
    let f = TensorDesc::f32([2, 3, 8, 8]);
    let err = op
        .infer(&[
            f.clone(),
            TensorDesc::f32([8, 7]),
            TensorDesc::f32([4, TABLE_COLS]),
        ])
        .unwrap_err();
    assert!(
        err.to_string().contains("region_match") && err.to_string().contains("[8, 8]"),
        "{err}"
    );
    assert!(op
        .infer(&[
            TensorDesc::f32([2, 4, 8, 8]),
            TensorDesc::f32([8, 8]),
            TensorDesc::f32([4, 8])
        ])
        .is_err());
    assert!(op
        .infer(&[f.clone(), TensorDesc::f32([8, 8]), TensorDesc::f32([4, 7])])
        .is_err());
    let zero = RegionMatch { step: 0, ..op };
    assert!(zero
        .infer(&[f, TensorDesc::f32([8, 8]), TensorDesc::f32([4, 8])])
        .is_err());
}

/// An L-shaped piece (no rotational symmetry, grasped off its centre like the suite's letters)
/// of half-size `r` pixels, centred at `c` and turned by `yaw`: coverage of pixel (x, y) by 4x4
/// supersampling.
fn l_piece(x: usize, y: usize, c: [f32; 2], r: f32, yaw: f32) -> f32 {
    let (s, co) = yaw.sin_cos();
    let mut n = 0;
    for k in 0..16 {
        let px = x as f32 + (k % 4) as f32 * 0.25 + 0.125 - c[0];
        let py = y as f32 + (k / 4) as f32 * 0.25 + 0.125 - c[1];
        // Into the piece's frame (rotate by -yaw).
        let (u, v) = ((co * px + s * py) / r, (-s * px + co * py) / r);
        let inside = (-1.0..=1.0).contains(&u) && (-1.0..=1.0).contains(&v);
        n += (inside && (u < -0.2 || v > 0.4)) as usize;
    }
    n as f32 / 16.0
}

/// Two images [B, 3, H, W] in [-1, 1]: a grey table with a red L piece at `a` in the first and
/// at `b`, turned by `turn`, in the last, plus a blue distractor of the same shape near each.
fn turn_scene(h: usize, w: usize, a: [f32; 2], b: [f32; 2], r: f32, turn: f32) -> [HostTensor; 2] {
    let table = [-0.6f32, -0.6, -0.55];
    let (red, blue) = ([0.8f32, -0.7, -0.6], [-0.7f32, -0.5, 0.8]);
    let paint = |c: [f32; 2], yaw: f32| {
        HostTensor::from_fn([1, 3, h, w], |i| {
            let (ch, y, x) = (i / (h * w), (i / w) % h, i % w);
            let obj = l_piece(x, y, c, r, yaw);
            let other = l_piece(x, y, [c[0] + 2.6 * r, c[1] - 2.4 * r], r, 0.3);
            table[ch] * (1.0 - obj - other).max(0.0) + red[ch] * obj + blue[ch] * other
        })
    };
    [paint(a, 0.4), paint(b, 0.4 + turn)]
}

/// The pixel (x, y) of a point of the L piece at `c` turned by `yaw`, off its centre like a
/// suction cup on a letter.
fn grasp_point(c: [f32; 2], r: f32, yaw: f32) -> [f32; 2] {
    let (s, co) = yaw.sin_cos();
    let (u, v) = (-0.6 * r, -0.3 * r);
    [c[0] + co * u - s * v, c[1] + s * u + co * v]
}

// Scores are sums of a few hundred exp products: the kernel adds in the CPU reference's order,
// so only exp/sin/cos rounding separates them. Sizes include odd ones, a window clipped by the
// image border, a point outside the image and the widest window the kernel holds.
#[test]
fn turn_match_matches_cpu() {
    let widest = (MAX_SIDE / 2 - 1) as f32 - 0.01;
    let cases: [(usize, usize, [f32; 4], f32, usize); 5] = [
        (64, 64, [20.3, 30.7, 40.2, 18.9], 8.0, 360),
        (17, 23, [3.2, 2.1, 14.9, 11.6], 4.5, 37),
        (31, 19, [0.4, 30.6, 18.8, 0.2], 6.0, 90),
        (40, 40, [-50.0, -50.0, 20.0, 20.0], 5.0, 24),
        (48, 45, [22.0, 24.5, 25.0, 20.0], widest, 64),
    ];
    for dtype in dtypes() {
        for (h, w, pts, radius, angles) in cases {
            let mut rng = Rng::new(5 + h as u64);
            let noisy = |t: HostTensor, rng: &mut Rng| {
                let data = t
                    .data
                    .iter()
                    .map(|v| v + (rng.next_u64() % 1000) as f32 / 5000.0 - 0.1)
                    .collect();
                HostTensor::new(t.shape.clone(), data).unwrap()
            };
            let [first, last] = turn_scene(h, w, [pts[0], pts[1]], [pts[2], pts[3]], 3.5, 0.9);
            let ins = [
                noisy(first, &mut rng),
                noisy(last, &mut rng),
                HostTensor::new([1, 4], pts.to_vec()).unwrap(),
            ];
            let op = TurnMatch {
                radius,
                sigma: 0.35,
                angles,
                keep: 0.05,
            };
            check_op(
                op,
                &ins,
                dtype,
                1e-3,
                1e-4,
                &format!("turn match {h}x{w} r{radius} a{angles}"),
            );
        }
    }
}

// A piece turned by a known angle, grasped off its centre and placed elsewhere beside a
// distractor of the same shape: the best turn is within 3 degrees of the truth for turns of
// both signs, on the GPU and the CPU reference alike, and a clip with nothing under either
// window reads no turn.
#[test]
fn turn_match_reads_a_known_turn() {
    let g = gpu();
    let op = TurnMatch::for_size(64);
    for turn in [0.0f32, 0.35, -1.2, 2.6] {
        let (a, b, r) = ([22.4, 35.1], [41.3, 20.6], 4.0);
        let [first, last] = turn_scene(64, 64, a, b, r, turn);
        let (p, q) = (grasp_point(a, r, 0.4), grasp_point(b, r, 0.4 + turn));
        let points = HostTensor::new([1, 4], vec![p[0], p[1], q[0], q[1]]).unwrap();
        let cpu = ops::run_cpu(&op, &[&first, &last, &points]).unwrap();
        let tensors: Vec<Tensor> = [&first, &last, &points]
            .iter()
            .map(|t| Tensor::upload(g, t, DType::F32).unwrap())
            .collect();
        let gpu_out = run_op(g, op, &tensors.iter().collect::<Vec<_>>()).unwrap();
        let gpu_scores = gpu_out[0].download(g).unwrap();
        for (name, scores) in [("cpu", &cpu[0]), ("gpu", &gpu_scores)] {
            let got = op.best(&scores.data).expect("a match");
            let err = (got - turn + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
                - std::f32::consts::PI;
            assert!(
                err.abs() < 3f32.to_radians(),
                "{name}: turn {turn} read as {got}"
            );
        }
    }
    let [first, last] = turn_scene(32, 32, [10.0, 10.0], [20.0, 20.0], 3.0, 0.5);
    let nowhere = HostTensor::new([1, 4], vec![-40.0, -40.0, 90.0, 90.0]).unwrap();
    let scores = ops::run_cpu(&op, &[&first, &last, &nowhere]).unwrap();
    assert!(scores[0].data.iter().all(|&s| s == 0.0));
    assert_eq!(op.best(&scores[0].data), None);
}

#[test]
fn turn_match_rejects_bad_shapes() {
    let op = TurnMatch::for_size(64);
    let img = TensorDesc::new([2, 3, 16, 16], DType::F32);
    let pts = TensorDesc::new([2, 4], DType::F32);
    assert!(op.infer(&[img.clone(), img.clone(), pts.clone()]).is_ok());
    let bad = [
        vec![
            img.clone(),
            TensorDesc::new([2, 3, 16, 15], DType::F32),
            pts.clone(),
        ],
        vec![
            img.clone(),
            img.clone(),
            TensorDesc::new([2, 2], DType::F32),
        ],
        vec![
            TensorDesc::new([2, 1, 16, 16], DType::F32),
            img.clone(),
            pts.clone(),
        ],
        vec![img.clone(), img.clone()],
    ];
    for ins in bad {
        let err = op.infer(&ins).unwrap_err().to_string();
        assert!(err.contains("turn_match"), "{err}");
    }
    let wide = TurnMatch {
        radius: MAX_SIDE as f32,
        ..op
    };
    let err = wide
        .infer(&[img.clone(), img, pts])
        .unwrap_err()
        .to_string();
    assert!(err.contains("radius"), "{err}");
}

// Random frames with a random fraction of changed pixels, picks inside, at the border and
// outside the image: the kernel runs the CPU reference's loop, so results are equal.
#[test]
fn pick_snap_matches_cpu() {
    let cases: [(usize, usize, usize, f32); 4] = [
        (3, 64, 64, 8.0),
        (5, 17, 23, 4.5),
        (2, 9, 31, 12.3),
        (70, 12, 12, 3.0),
    ];
    for dtype in dtypes() {
        for (b, h, w, radius) in cases {
            let mut rng = Rng::new(3 + h as u64 * 7 + b as u64);
            let first = HostTensor::from_fn([b, 3, h, w], |_| -0.5);
            let last = HostTensor::from_fn([b, 3, h, w], |_| {
                if rng.next_u64().is_multiple_of(13) {
                    0.4
                } else {
                    -0.5
                }
            });
            let picks = HostTensor::from_fn([b, 2], |i| {
                let side = if i % 2 == 0 { w } else { h } as u64;
                (rng.next_u64() % (side * 140)) as f32 / 100.0 - 0.2 * side as f32
            });
            let op = PickSnap {
                radius,
                threshold: 0.47,
            };
            check_op(
                op,
                &[first, last, picks],
                dtype,
                0.0,
                0.0,
                &format!("pick snap {b}x{h}x{w} r{radius}"),
            );
        }
    }
}

// An object that left a 4x3 block at (10..14, 20..23): a pick on its interior stays, one 3 px to
// its left or on its edge moves to the nearest interior pixel, one beyond the radius or over an
// unchanged frame stays, and a one-pixel-wide stroke (no interior) takes its nearest pixel.
#[test]
fn pick_snap_moves_a_missed_pick_onto_the_object() {
    let (h, w) = (32, 32);
    let first = HostTensor::from_fn([1, 3, h, w], |i| {
        let (y, x) = ((i / w) % h, i % w);
        if (10..14).contains(&x) && (20..23).contains(&y) {
            0.8
        } else {
            -0.5
        }
    });
    let last = HostTensor::from_fn([1, 3, h, w], |_| -0.5);
    let op = PickSnap::for_size(64);
    let snap = |from: &HostTensor, p: [f32; 2]| {
        let picks = HostTensor::new([1, 2], p.to_vec()).unwrap();
        ops::run_cpu(&op, &[from, &last, &picks]).unwrap()[0]
            .data
            .clone()
    };
    assert_eq!(snap(&first, [11.3, 21.7]), vec![11.3, 21.7]);
    assert_eq!(snap(&first, [7.2, 21.6]), vec![11.5, 21.5]);
    assert_eq!(snap(&first, [10.2, 20.1]), vec![11.5, 21.5]);
    assert_eq!(snap(&first, [25.0, 5.0]), vec![25.0, 5.0]);
    assert_eq!(snap(&last, [7.2, 21.6]), vec![7.2, 21.6]);
    let stroke = HostTensor::from_fn([1, 3, h, w], |i| {
        let (y, x) = ((i / w) % h, i % w);
        if x == 5 && (3..20).contains(&y) {
            0.8
        } else {
            -0.5
        }
    });
    assert_eq!(snap(&stroke, [8.1, 9.7]), vec![5.5, 9.5]);
    let bad = TensorDesc::new([1, 3], DType::F32);
    let img = TensorDesc::new([1, 3, h, w], DType::F32);
    let err = op.infer(&[img.clone(), img, bad]).unwrap_err().to_string();
    assert!(err.contains("pick_snap") && err.contains("picks"), "{err}");
}

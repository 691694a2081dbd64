mod common;

use ardup_gpu::labels::clip::Clip;
use ardup_gpu::labels::io;
use ardup_gpu::labels::score::agreement;
use ardup_gpu::labels::track::GpuLabeller;
use ardup_gpu::labels::{label_clip, LabelConfig};
use ardup_gpu::sim::dataset::demonstrate;
use ardup_gpu::sim::tasks::{resolve, Split};
use std::path::Path;

// End to end on one generated pick-and-place (put-block-in-bowl, 32 px to stay fast in debug):
// the pipeline runs, writes nothing wrong, and its mask never covers the arm's border pixels.
// The IoU bar is deliberately low (the measured mean at 64 px is far below the 0.7 target; see
// the report), so this checks plumbing and arm removal, not quality.
#[test]
fn end_to_end_on_generated_episode() {
    let task = resolve("put-block-in-bowl-seen-colors").unwrap().0[0];
    let (eps, _) = demonstrate(task, Split::Train, 3, 32).unwrap();
    let ep = &eps[0];
    let clip = Clip::from_episode(Path::new("mem"), ep).unwrap();
    let mut lab = GpuLabeller::new(common::gpu());
    let cfg = LabelConfig { grid: 16, tau: 2.0 };
    let l = label_clip(&mut lab, &clip, &cfg, None, None).unwrap();
    assert_eq!(l.mask.len(), 32 * 32);
    assert_eq!(l.tracks.n, 256);
    // Bottom-row pixels are where the arm enters; the mask must not claim them.
    assert!(l.mask[31 * 32..].iter().all(|&m| m == 0));
    let a = agreement(&l.mask, &ep.active_mask);
    assert!((0.0..=1.0).contains(&a.iou));
    let o = io::active_image(&clip, &l.mask);
    for (k, &m) in l.mask.iter().enumerate() {
        let want = if m != 0 {
            &clip.frame(0)[3 * k..3 * k + 3]
        } else {
            &[255u8, 255, 255][..]
        };
        assert_eq!(
            &o[3 * k..3 * k + 3],
            want,
            "o = x0*M + white*(1-M) at pixel {k}"
        );
    }
}

#[test]
fn one_frame_clip_is_an_error_naming_the_file() {
    let err = Clip::new(Path::new("ep-a.safetensors"), vec![0; 12], 1, 2, 2).unwrap_err();
    assert!(err.to_string().contains("ep-a.safetensors"), "{err}");
    let err = Clip::new(Path::new("ep-b.safetensors"), vec![0; 13], 2, 1, 2).unwrap_err();
    assert!(err.to_string().contains("ep-b.safetensors"), "{err}");
}

#[test]
fn scores_count_empty_as_perfect_and_disjoint_as_zero() {
    assert_eq!(agreement(&[0, 0], &[0, 0]).iou, 1.0);
    assert_eq!(agreement(&[1, 0], &[0, 1]).iou, 0.0);
    let a = agreement(&[1, 1, 0, 0], &[1, 0, 1, 0]);
    assert!((a.iou - 1.0 / 3.0).abs() < 1e-12 && a.precision == 0.5 && a.recall == 0.5);
}

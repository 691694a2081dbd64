//! Fig. 5-style pictures: three panels side by side, upscaled so small clips stay readable:
//! (1) x0 with every moving track drawn through its visible positions (red, start marked) and
//! static points as faint green dots; (2) x0 dimmed with the moving points' first-frame
//! positions (yellow); (3) the mask overlaid on x0 in red, and what was dropped as arm in blue.

use super::clip::Clip;
use super::Labelled;

struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn from_x0(clip: &Clip, scale: usize, dim: f32) -> Canvas {
        let (w, h) = (clip.w * scale, clip.h * scale);
        let x0 = clip.frame(0);
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let s = ((y / scale) * clip.w + x / scale) * 3;
                for c in 0..3 {
                    rgb[(y * w + x) * 3 + c] = (x0[s + c] as f32 * dim) as u8;
                }
            }
        }
        Canvas { w, h, rgb }
    }

    fn blend(&mut self, x: i64, y: i64, c: [u8; 3], a: f32) {
        if x < 0 || y < 0 || x as usize >= self.w || y as usize >= self.h {
            return;
        }
        let k = (y as usize * self.w + x as usize) * 3;
        for (dst, &src) in self.rgb[k..k + 3].iter_mut().zip(&c) {
            *dst = (*dst as f32 * (1.0 - a) + src as f32 * a) as u8;
        }
    }

    fn dot(&mut self, p: [f32; 2], r: i64, c: [u8; 3], a: f32) {
        let (cx, cy) = (p[0].round() as i64, p[1].round() as i64);
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r {
                    self.blend(cx + dx, cy + dy, c, a);
                }
            }
        }
    }

    fn line(&mut self, a: [f32; 2], b: [f32; 2], c: [u8; 3]) {
        let n = (b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil().max(1.0) as usize;
        for k in 0..=n {
            let t = k as f32 / n as f32;
            let p = [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t];
            self.blend(p[0].round() as i64, p[1].round() as i64, c, 0.9);
        }
    }
}

/// The three panels as one RGB8 image (width, height, data).
pub fn render(clip: &Clip, l: &Labelled) -> (usize, usize, Vec<u8>) {
    let scale = (256 / clip.w.max(1)).max(1);
    let s = scale as f32;
    let up = |p: [f32; 2]| [(p[0] + 0.5) * s - 0.5, (p[1] + 0.5) * s - 0.5];
    let mut tracks = Canvas::from_x0(clip, scale, 1.0);
    let mut points = Canvas::from_x0(clip, scale, 0.5);
    let mut overlay = Canvas::from_x0(clip, scale, 1.0);
    let r = (scale as i64 / 3).max(1);
    for i in 0..l.tracks.n {
        if !l.moving[i] {
            if i % 3 == 0 {
                tracks.dot(up(l.tracks.at(i, 0)), 0, [60, 220, 60], 0.5);
            }
            continue;
        }
        let mut last = l.tracks.at(i, 0);
        for f in 1..l.tracks.t {
            if l.tracks.visible(i, f) {
                let p = l.tracks.at(i, f);
                tracks.line(up(last), up(p), [255, 60, 60]);
                last = p;
            }
        }
        tracks.dot(up(l.tracks.at(i, 0)), r, [255, 255, 255], 0.9);
        points.dot(up(l.points[i]), r, [255, 230, 40], 1.0);
    }
    for y in 0..overlay.h {
        for x in 0..overlay.w {
            let k = (y / scale) * clip.w + x / scale;
            if l.mask[k] != 0 {
                overlay.blend(x as i64, y as i64, [255, 40, 40], 0.55);
            } else if l.arm[k] != 0 {
                overlay.blend(x as i64, y as i64, [40, 90, 255], 0.55);
            }
        }
    }
    let (w, h, gap) = (tracks.w, tracks.h, 4);
    let total_w = 3 * w + 2 * gap;
    let mut out = vec![255u8; total_w * h * 3];
    for (p, canvas) in [tracks, points, overlay].iter().enumerate() {
        for y in 0..h {
            let dst = (y * total_w + p * (w + gap)) * 3;
            out[dst..dst + w * 3].copy_from_slice(&canvas.rgb[y * w * 3..(y + 1) * w * 3]);
        }
    }
    (total_w, h, out)
}

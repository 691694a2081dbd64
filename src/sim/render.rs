//! CPU rasteriser for the fixed top-down orthographic camera. Each pixel is supersampled 2x2;
//! objects are painted from low to high with a soft drop shadow whose offset and blur grow with
//! height, and a slight scale-up with height stands in for perspective. The arm is painted last.

use super::world::{Kind, Object, Shape, World, ARM_BASE, BOWL_INNER, TABLE, WALL};

/// Id of table pixels and of arm pixels in the id map.
pub const TABLE_ID: u8 = 0;
pub const ARM_ID: u8 = 255;

const SS: usize = 2;
const TABLE_RGB: [f32; 3] = [46.0, 52.0, 60.0];
const ARM_RGB: [f32; 3] = [128.0, 132.0, 140.0];
const CUP_RGB: [f32; 3] = [88.0, 92.0, 100.0];
const ARM_WIDTH: f32 = 0.016;
const CUP_RADIUS: f32 = 0.011;

/// An RGB8 image, row-major [H, W, 3].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// One rendered observation: the image and the per-pixel object ids.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub image: Image,
    pub ids: Vec<u8>,
}

/// Apparent scale of something at height z (a camera 3.5 m up would give about this much).
fn height_scale(z: f32) -> f32 {
    1.0 + 0.6 * z
}

struct Canvas {
    n: usize,
    px: f32, // metres per sample
    rgb: Vec<[f32; 3]>,
    ids: Vec<u8>,
}

impl Canvas {
    fn new(size: usize) -> Self {
        let n = size * SS;
        Canvas {
            n,
            px: TABLE / n as f32,
            rgb: vec![TABLE_RGB; n * n],
            ids: vec![TABLE_ID; n * n],
        }
    }

    /// Sample index range covering the world disc (cx, cy, r), clipped to the canvas.
    fn span(&self, cx: f32, cy: f32, r: f32) -> Option<(usize, usize, usize, usize)> {
        let to = |v: f32| (v / self.px).floor();
        let (x0, x1) = (to(cx - r).max(0.0), to(cx + r) + 1.0);
        let (y0, y1) = (to(cy - r).max(0.0), to(cy + r) + 1.0);
        let n = self.n as f32;
        if x0 >= n || y0 >= n || x1 <= 0.0 || y1 <= 0.0 {
            return None;
        }
        Some((
            x0 as usize,
            (x1.min(n)) as usize,
            y0 as usize,
            (y1.min(n)) as usize,
        ))
    }

    fn centre(&self, i: usize) -> f32 {
        (i as f32 + 0.5) * self.px
    }

    /// Paints every sample for which `colour` returns Some.
    fn paint(
        &mut self,
        bound: (f32, f32, f32),
        id: u8,
        mut colour: impl FnMut(f32, f32) -> Option<[f32; 3]>,
    ) {
        let Some((x0, x1, y0, y1)) = self.span(bound.0, bound.1, bound.2) else {
            return;
        };
        for j in y0..y1 {
            let wy = self.centre(j);
            for i in x0..x1 {
                if let Some(c) = colour(self.centre(i), wy) {
                    let k = j * self.n + i;
                    self.rgb[k] = c;
                    self.ids[k] = id;
                }
            }
        }
    }

    /// Darkens the canvas under a blurred copy of a footprint: coverage is rasterised into a
    /// local mask, box-blurred (separably) and used as shadow alpha.
    fn shadow(
        &mut self,
        bound: (f32, f32, f32),
        blur: f32,
        strength: f32,
        covers: impl Fn(f32, f32) -> bool,
    ) {
        let rad = (blur / self.px).round() as usize;
        let Some((x0, x1, y0, y1)) = self.span(bound.0, bound.1, bound.2 + blur) else {
            return;
        };
        let (w, h) = (x1 - x0, y1 - y0);
        let mut mask = vec![0.0f32; w * h];
        for j in 0..h {
            for i in 0..w {
                if covers(self.centre(x0 + i), self.centre(y0 + j)) {
                    mask[j * w + i] = 1.0;
                }
            }
        }
        if rad > 0 {
            box_blur(&mut mask, w, h, rad);
        }
        for j in 0..h {
            for i in 0..w {
                let a = mask[j * w + i] * strength;
                if a > 0.0 {
                    let c = &mut self.rgb[(y0 + j) * self.n + x0 + i];
                    for v in c.iter_mut() {
                        *v *= 1.0 - a;
                    }
                }
            }
        }
    }

    fn finish(self, size: usize) -> Frame {
        let mut data = Vec::with_capacity(size * size * 3);
        let mut ids = Vec::with_capacity(size * size);
        let inv = 1.0 / (SS * SS) as f32;
        for y in 0..size {
            for x in 0..size {
                let mut acc = [0.0f32; 3];
                for dy in 0..SS {
                    for dx in 0..SS {
                        let c = self.rgb[(y * SS + dy) * self.n + x * SS + dx];
                        for (a, v) in acc.iter_mut().zip(c) {
                            *a += v;
                        }
                    }
                }
                data.extend(
                    acc.iter()
                        .map(|a| (a * inv).round().clamp(0.0, 255.0) as u8),
                );
                // The id of a pixel is that of its lower-right centre sample (deterministic, and
                // the sample nearest the pixel centre for SS = 2).
                ids.push(self.ids[(y * SS + SS / 2) * self.n + x * SS + SS / 2]);
            }
        }
        Frame {
            image: Image {
                width: size,
                height: size,
                data,
            },
            ids,
        }
    }
}

fn box_blur(mask: &mut [f32], w: usize, h: usize, r: usize) {
    let mut tmp = vec![0.0f32; mask.len()];
    let norm = 1.0 / (2 * r + 1) as f32;
    for j in 0..h {
        for i in 0..w {
            let (a, b) = (i.saturating_sub(r), (i + r).min(w - 1));
            tmp[j * w + i] = mask[j * w + a..=j * w + b].iter().sum::<f32>() * norm;
        }
    }
    for j in 0..h {
        for i in 0..w {
            let (a, b) = (j.saturating_sub(r), (j + r).min(h - 1));
            mask[j * w + i] = (a..=b).map(|k| tmp[k * w + i]).sum::<f32>() * norm;
        }
    }
}

fn rgbf(c: [u8; 3], k: f32) -> [f32; 3] {
    [c[0] as f32 * k, c[1] as f32 * k, c[2] as f32 * k]
}

/// Colour of an object at local point l, or None outside it.
fn object_colour(o: &Object, l: [f32; 2]) -> Option<[f32; 3]> {
    if !o.shape.contains(l[0], l[1]) {
        return None;
    }
    Some(match (o.kind, o.shape) {
        (Kind::Bowl, Shape::Disc { r }) => {
            let d = (l[0] * l[0] + l[1] * l[1]).sqrt() / r;
            rgbf(o.rgb, if d > BOWL_INNER { 1.0 } else { 0.62 + 0.3 * d })
        }
        (Kind::Container, Shape::Rect { hx, hy }) => {
            let inner = l[0].abs() <= hx - WALL && l[1].abs() <= hy - WALL;
            rgbf(o.rgb, if inner { 0.6 } else { 1.0 })
        }
        _ => rgbf(o.rgb, 1.0),
    })
}

fn draw_object(c: &mut Canvas, o: &Object) {
    let s = height_scale(o.top());
    let (cx, cy) = (o.pos[0], o.pos[1]);
    let bound = o.shape.bound() * s;
    let local = |x: f32, y: f32| {
        let l = o.to_local(cx + (x - cx) / s, cy + (y - cy) / s);
        [l[0], l[1]]
    };
    if o.kind != Kind::Mark && o.kind != Kind::Slab {
        // Light from the upper left: the shadow falls down-right, further and softer when high.
        let off = 0.003 + 0.12 * o.pos[2];
        let blur = 0.002 + 0.06 * o.pos[2];
        let strength = (0.5 - o.pos[2]).clamp(0.2, 0.5);
        let sx = cx + off;
        let sy = cy + off;
        c.shadow((sx, sy, bound), blur, strength, |x, y| {
            let l = local(x - off, y - off);
            o.shape.contains(l[0], l[1])
        });
    }
    c.paint((cx, cy, bound), o.id, |x, y| object_colour(o, local(x, y)));
}

fn seg_dist(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
    let (wx, wy) = (p[0] - a[0], p[1] - a[1]);
    let len2 = (vx * vx + vy * vy).max(1e-12);
    let t = ((wx * vx + wy * vy) / len2).clamp(0.0, 1.0);
    let (dx, dy) = (wx - t * vx, wy - t * vy);
    (dx * dx + dy * dy).sqrt()
}

/// The arm: a grey link from below the bottom border to the effector, and the suction cup.
fn draw_arm(c: &mut Canvas, w: &World) {
    let e = w.effector;
    let s = height_scale(e.pos[2]);
    let tip = [e.pos[0], e.pos[1]];
    let half = ARM_WIDTH * s / 2.0;
    let cup = CUP_RADIUS * s;
    let mid = [(tip[0] + ARM_BASE[0]) / 2.0, (tip[1] + ARM_BASE[1]) / 2.0];
    let reach = seg_dist(tip, mid, mid) + half + cup;
    let off = 0.003 + 0.12 * e.pos[2];
    let blur = 0.002 + 0.06 * e.pos[2];
    let covers = |x: f32, y: f32| {
        let p = [x, y];
        seg_dist(p, ARM_BASE, tip) <= half || seg_dist(p, tip, tip) <= cup
    };
    c.shadow((mid[0] + off, mid[1] + off, reach), blur, 0.3, |x, y| {
        covers(x - off, y - off)
    });
    let suction = e.suction;
    c.paint((mid[0], mid[1], reach), ARM_ID, |x, y| {
        let p = [x, y];
        let d = seg_dist(p, tip, tip);
        if d <= cup {
            // Suction on shows as a dark centre in the cup.
            Some(if suction && d < cup * 0.45 {
                [30.0, 30.0, 34.0]
            } else {
                CUP_RGB
            })
        } else if seg_dist(p, ARM_BASE, tip) <= half {
            Some(ARM_RGB)
        } else {
            None
        }
    });
}

/// Draw order: by resting height, so things on top of others come later. Containers and bowls
/// sort by their floor so their contents are painted over them.
fn draw_key(o: &Object) -> f32 {
    match o.kind {
        Kind::Mark => o.top() + 0.0005,
        Kind::Bowl | Kind::Container => o.pos[2],
        _ => o.top(),
    }
}

pub fn render(world: &World, size: usize) -> Frame {
    let mut c = Canvas::new(size);
    let mut order: Vec<usize> = (0..world.objects.len()).collect();
    order.sort_by(|&a, &b| {
        draw_key(&world.objects[a])
            .total_cmp(&draw_key(&world.objects[b]))
            .then(a.cmp(&b))
    });
    for k in order {
        draw_object(&mut c, &world.objects[k]);
    }
    draw_arm(&mut c, world);
    c.finish(size)
}

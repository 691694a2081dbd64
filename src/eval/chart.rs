//! The success-rate bar chart: one group of bars per task (and "all"), one bar per variant,
//! 95 % Wilson whiskers, a legend and a 0-100 % axis. Drawn with `image` and the built-in
//! glyphs of [`super::glyphs`], so it needs no font file or plotting stack.

use image::{Rgb, RgbImage};

use super::glyphs;
use super::report::{short_task, Row};

const WIDTH: u32 = 760;
const HEIGHT: u32 = 440;
const LEFT: i64 = 64;
const RIGHT: i64 = 20;
const TOP: i64 = 70;
const BOTTOM: i64 = 56;

const BG: Rgb<u8> = Rgb([255, 255, 255]);
const INK: Rgb<u8> = Rgb([30, 30, 30]);
const GRID: Rgb<u8> = Rgb([222, 222, 222]);
/// Colour-blind-safe (Okabe-Ito) bar colours, by variant order.
const PALETTE: [Rgb<u8>; 4] = [
    Rgb([0, 114, 178]),
    Rgb([213, 94, 0]),
    Rgb([0, 158, 115]),
    Rgb([204, 121, 167]),
];

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb<u8>) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.set(x, y, c);
            }
        }
    }

    fn text(&mut self, s: &str, x: i64, y: i64, scale: usize, c: Rgb<u8>) {
        let img = &mut self.img;
        glyphs::draw(s, x, y, scale, &mut |px, py| {
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, c);
            }
        });
    }

    fn text_centred(&mut self, s: &str, cx: i64, y: i64, scale: usize, c: Rgb<u8>) {
        let w = glyphs::text_width(s, scale) as i64;
        self.text(s, cx - w / 2, y, scale, c);
    }
}

fn ordered<'a>(rows: &'a [Row], key: impl Fn(&'a Row) -> &'a str) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for r in rows {
        let k = key(r);
        if !out.contains(&k) {
            out.push(k);
        }
    }
    out
}

/// The chart of `rows` (any subset of variants and tasks, in first-seen order).
pub fn success_chart(rows: &[Row], title: &str) -> RgbImage {
    let mut cv = Canvas {
        img: RgbImage::from_pixel(WIDTH, HEIGHT, BG),
    };
    let variants = ordered(rows, |r| r.variant.as_str());
    let tasks = ordered(rows, |r| r.task.as_str());
    let (x0, x1) = (LEFT, WIDTH as i64 - RIGHT);
    let (y_top, y_base) = (TOP, HEIGHT as i64 - BOTTOM);
    let y_of = |p: f64| y_base - ((y_base - y_top) as f64 * p.clamp(0.0, 1.0)).round() as i64;

    cv.text(title, LEFT, 10, 2, INK);
    for tick in 0..=4 {
        let p = tick as f64 / 4.0;
        let y = y_of(p);
        cv.rect(x0, y, x1, y, GRID);
        let label = format!("{}%", tick * 25);
        let w = glyphs::text_width(&label, 1) as i64;
        cv.text(&label, x0 - 8 - w, y - 3, 1, INK);
    }
    cv.rect(x0, y_top, x0, y_base, INK);
    cv.rect(x0, y_base, x1, y_base, INK);

    let groups = tasks.len().max(1) as i64;
    let group_w = (x1 - x0) / groups;
    let bar_w = ((group_w * 3 / 4) / variants.len().max(1) as i64).max(2);
    for (ti, task) in tasks.iter().enumerate() {
        let gx = x0 + ti as i64 * group_w + (group_w - bar_w * variants.len() as i64) / 2;
        for (vi, variant) in variants.iter().enumerate() {
            let Some(r) = rows
                .iter()
                .find(|r| r.task == *task && r.variant == *variant)
            else {
                continue;
            };
            let colour = PALETTE[vi % PALETTE.len()];
            let bx = gx + vi as i64 * bar_w;
            // A 0 % bar keeps a 2-pixel stub so its colour still shows.
            let top = y_of(r.success_rate).min(y_base - 2);
            cv.rect(bx + 1, top, bx + bar_w - 2, y_base - 1, colour);
            whisker(&mut cv, bx + bar_w / 2, y_of(r.ci95[0]), y_of(r.ci95[1]));
        }
        let cx = x0 + ti as i64 * group_w + group_w / 2;
        cv.text_centred(short_task(task), cx, y_base + 10, 1, INK);
    }
    legend(&mut cv, &variants);
    cv.img
}

fn whisker(cv: &mut Canvas, x: i64, y_lo: i64, y_hi: i64) {
    cv.rect(x, y_hi, x, y_lo, INK);
    cv.rect(x - 4, y_hi, x + 4, y_hi, INK);
    cv.rect(x - 4, y_lo, x + 4, y_lo, INK);
}

fn legend(cv: &mut Canvas, variants: &[&str]) {
    let mut x = LEFT;
    let y = 40;
    for (vi, v) in variants.iter().enumerate() {
        cv.rect(x, y, x + 11, y + 11, PALETTE[vi % PALETTE.len()]);
        cv.text(v, x + 18, y + 2, 1, INK);
        x += 18 + glyphs::text_width(v, 1) as i64 + 28;
    }
    let note = "WHISKERS: 95% WILSON CI";
    let w = glyphs::text_width(note, 1) as i64;
    cv.text(note, WIDTH as i64 - RIGHT - w, y + 2, 1, INK);
}

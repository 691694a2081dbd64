//! Bar charts of a rate per row (success, right-object grasps): one group of bars per task
//! (and "all"), one bar per variant, 95 % whiskers, a legend, and an axis from 0 to the
//! smallest of 10, 25, 50 and 100 % that holds every whisker (rates of a few percent would be
//! invisible on a fixed 0-100 % axis). Drawn with `image` and the built-in glyphs of
//! [`super::glyphs`], so it needs no font file or plotting stack.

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

/// A rate in [0, 1] and its 95 % interval.
pub type RateWithCi = (f64, [f64; 2]);

/// What one chart shows: a rate and its interval per row (None: no bar), and the legend's
/// note on the whiskers.
pub struct Metric {
    pub value: fn(&Row) -> Option<RateWithCi>,
    pub whiskers: &'static str,
}

/// Success rate with its Wilson interval.
pub const SUCCESS: Metric = Metric {
    value: |r| Some((r.success_rate, r.ci95)),
    whiskers: "WHISKERS: 95% WILSON CI",
};

/// Right-object grasps per step with the episode-clustered interval.
pub const RIGHT_PICKS: Metric = Metric {
    value: |r| r.right_pick_rate.zip(r.right_pick_ci95),
    whiskers: "WHISKERS: 95% CI, EPISODES AS UNITS",
};

/// The axis' top: the smallest of 10, 25, 50 and 100 % that holds every whisker.
pub fn axis_top(rows: &[Row], metric: &Metric) -> f64 {
    let highest = rows
        .iter()
        .filter_map(|r| (metric.value)(r))
        .map(|(v, ci)| v.max(ci[1]))
        .fold(0.0, f64::max);
    [0.1, 0.25, 0.5, 1.0]
        .into_iter()
        .find(|&top| highest <= top + 1e-12)
        .unwrap_or(1.0)
}

/// The chart of `metric` over `rows` (any subset of variants and tasks, in first-seen order).
pub fn bar_chart(rows: &[Row], title: &str, metric: &Metric) -> RgbImage {
    let mut cv = Canvas {
        img: RgbImage::from_pixel(WIDTH, HEIGHT, BG),
    };
    let variants = ordered(rows, |r| r.variant.as_str());
    let tasks = ordered(rows, |r| r.task.as_str());
    let (x0, x1) = (LEFT, WIDTH as i64 - RIGHT);
    let (y_top, y_base) = (TOP, HEIGHT as i64 - BOTTOM);
    let top = axis_top(rows, metric);
    let y_of =
        |p: f64| y_base - ((y_base - y_top) as f64 * (p / top).clamp(0.0, 1.0)).round() as i64;

    cv.text(title, LEFT, 10, 2, INK);
    for tick in 0..=4 {
        let p = top * tick as f64 / 4.0;
        let y = y_of(p);
        cv.rect(x0, y, x1, y, GRID);
        let label = format!("{:.1}", 100.0 * p);
        let label = format!("{}%", label.trim_end_matches(".0"));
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
            let Some((value, ci)) = rows
                .iter()
                .find(|r| r.task == *task && r.variant == *variant)
                .and_then(|r| (metric.value)(r))
            else {
                continue;
            };
            let colour = PALETTE[vi % PALETTE.len()];
            let bx = gx + vi as i64 * bar_w;
            // A 0 % bar keeps a 2-pixel stub so its colour still shows.
            let bar_top = y_of(value).min(y_base - 2);
            cv.rect(bx + 1, bar_top, bx + bar_w - 2, y_base - 1, colour);
            whisker(&mut cv, bx + bar_w / 2, y_of(ci[0]), y_of(ci[1]));
        }
        let cx = x0 + ti as i64 * group_w + group_w / 2;
        cv.text_centred(short_task(task), cx, y_base + 10, 1, INK);
    }
    legend(&mut cv, &variants, metric.whiskers);
    cv.img
}

fn whisker(cv: &mut Canvas, x: i64, y_lo: i64, y_hi: i64) {
    cv.rect(x, y_hi, x, y_lo, INK);
    cv.rect(x - 4, y_hi, x + 4, y_hi, INK);
    cv.rect(x - 4, y_lo, x + 4, y_lo, INK);
}

fn legend(cv: &mut Canvas, variants: &[&str], note: &str) {
    let mut x = LEFT;
    let y = 40;
    for (vi, v) in variants.iter().enumerate() {
        cv.rect(x, y, x + 11, y + 11, PALETTE[vi % PALETTE.len()]);
        cv.text(v, x + 18, y + 2, 1, INK);
        x += 18 + glyphs::text_width(v, 1) as i64 + 28;
    }
    let w = glyphs::text_width(note, 1) as i64;
    cv.text(note, WIDTH as i64 - RIGHT - w, y + 2, 1, INK);
}

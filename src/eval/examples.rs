//! Example plan GIFs: each frame shows x0, the active region the planner used, and planned
//! frame k (k = 0 shows x0 again), side by side and labelled.

use std::fs;
use std::path::Path;

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, Rgba, RgbaImage};

use super::glyphs;
use crate::error::{Error, Result};

/// Panels are upscaled by an integer factor to at least this width, so labels fit.
const MIN_PANEL: usize = 128;
const LABEL_H: usize = 14;
const PANELS: usize = 3;

/// The images of one example (RGB8, `side` x `side`).
pub struct ExampleImages {
    pub side: usize,
    pub x0: Vec<u8>,
    /// None for a planner without an active region.
    pub region: Option<Vec<u8>>,
    pub frames: Vec<Vec<u8>>,
}

fn scale_of(side: usize) -> usize {
    MIN_PANEL.div_ceil(side.max(1)).max(1)
}

fn blit(canvas: &mut RgbaImage, rgb: &[u8], side: usize, panel: usize) {
    let k = scale_of(side);
    let ox = panel * side * k;
    for y in 0..side * k {
        for x in 0..side * k {
            let i = ((y / k) * side + x / k) * 3;
            let px = Rgba([rgb[i], rgb[i + 1], rgb[i + 2], 255]);
            canvas.put_pixel((ox + x) as u32, y as u32, px);
        }
    }
}

fn label(canvas: &mut RgbaImage, text: &str, side: usize, panel: usize) {
    let panel_w = side * scale_of(side);
    let w = glyphs::text_width(text, 1);
    let x = (panel * panel_w + panel_w.saturating_sub(w) / 2) as i64;
    let y = (panel_w + 4) as i64;
    let (cw, ch) = canvas.dimensions();
    glyphs::draw(text, x, y, 1, &mut |px, py| {
        if px >= 0 && py >= 0 && (px as u32) < cw && (py as u32) < ch {
            canvas.put_pixel(px as u32, py as u32, Rgba([20, 20, 20, 255]));
        }
    });
}

fn panel_frame(ex: &ExampleImages, k: usize) -> RgbaImage {
    let s = ex.side;
    let panel_w = s * scale_of(s);
    let mut c = RgbaImage::from_pixel(
        (PANELS * panel_w) as u32,
        (panel_w + LABEL_H) as u32,
        Rgba([255, 255, 255, 255]),
    );
    blit(&mut c, &ex.x0, s, 0);
    label(&mut c, "X0", s, 0);
    match &ex.region {
        Some(r) => {
            blit(&mut c, r, s, 1);
            label(&mut c, "ACTIVE REGION", s, 1);
        }
        None => label(&mut c, "NO AR", s, 1),
    }
    let current = if k == 0 { &ex.x0 } else { &ex.frames[k - 1] };
    blit(&mut c, current, s, 2);
    label(&mut c, &format!("FRAME {k}"), s, 2);
    c
}

/// Writes the GIF (x0 held longer, then the planned frames).
pub fn write_gif(path: &Path, ex: &ExampleImages) -> Result<()> {
    let io = |e: &dyn std::fmt::Display| Error::file(path, e.to_string());
    let file = fs::File::create(path).map_err(|e| io(&e))?;
    let mut enc = GifEncoder::new(file);
    enc.set_repeat(Repeat::Infinite).map_err(|e| io(&e))?;
    for k in 0..=ex.frames.len() {
        let ms = if k == 0 { 700 } else { 300 };
        let frame = Frame::from_parts(panel_frame(ex, k), 0, 0, Delay::from_numer_denom_ms(ms, 1));
        enc.encode_frame(frame).map_err(|e| io(&e))?;
    }
    Ok(())
}

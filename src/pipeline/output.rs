//! The plan folder: written into a hidden sibling temp folder and renamed into place, so a
//! failure at any point leaves no half-written output.
//!
//! Layout (sample 0 at the top; sample k > 0 in `sample_k/` with the same image files):
//! `active_region.png`, `active_region_overlay.png` (o blended on x0), `frames/01.png` ..
//! `frames/06.png`, `plan.gif` (x0 then the six frames), `plan_large.gif` and
//! `active_region_overlay_large.png` (the same enlarged to about 256 px, nearest neighbour),
//! `actions.json`, `latents.safetensors`
//! (`x0` [1, L, h, w], `active_region` [K, L, h, w], `plan` [K, 6, L, h, w]), `report.json`.

use std::fs;
use std::path::{Path, PathBuf};

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbImage, RgbaImage};
use serde_json::{json, Value};

use super::{tensor_to_rgb, Plan, ACTION_NAMES, ACTION_UNITS, HORIZON};
use crate::error::{Error, Result};

/// A temp folder that becomes `target` on [`OutDir::commit`] and is removed otherwise.
pub struct OutDir {
    target: PathBuf,
    tmp: PathBuf,
    force: bool,
    committed: bool,
    /// Lets the CLI's signal handler remove `tmp` when the run is interrupted.
    _interrupt: crate::interrupt::Guard,
}

fn is_empty_dir(p: &Path) -> Result<bool> {
    Ok(fs::read_dir(p)
        .map_err(|e| Error::file(p, format!("cannot read the output folder: {e}")))?
        .next()
        .is_none())
}

impl OutDir {
    /// Refuses an existing non-empty `target` unless `force`, and an unwritable parent.
    pub fn create(target: &Path, force: bool) -> Result<OutDir> {
        if target.exists() {
            if !target.is_dir() {
                return Err(Error::file(
                    target,
                    "the output path exists and is not a folder",
                ));
            }
            if !force && !is_empty_dir(target)? {
                return Err(Error::file(
                    target,
                    "the output folder exists and is not empty (pass --force to replace it)",
                ));
            }
        }
        let name = target
            .file_name()
            .ok_or_else(|| Error::file(target, "the output path has no folder name"))?
            .to_string_lossy()
            .to_string();
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        remove_stale_temporaries(&parent, &name);
        let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(|e| Error::file(&tmp, e.to_string()))?;
        }
        fs::create_dir_all(&tmp)
            .map_err(|e| Error::file(target, format!("cannot create the output folder: {e}")))?;
        Ok(OutDir {
            target: target.to_path_buf(),
            _interrupt: crate::interrupt::Guard::register(&tmp),
            tmp,
            force,
            committed: false,
        })
    }

    /// Where to write until commit.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    pub fn commit(mut self) -> Result<PathBuf> {
        if self.target.exists() {
            let res = if self.force {
                fs::remove_dir_all(&self.target)
            } else {
                fs::remove_dir(&self.target)
            };
            res.map_err(|e| Error::file(&self.target, format!("cannot replace: {e}")))?;
        }
        fs::rename(&self.tmp, &self.target).map_err(|e| {
            Error::file(
                &self.target,
                format!("cannot move the plan into place: {e}"),
            )
        })?;
        self.committed = true;
        Ok(self.target.clone())
    }
}

/// Temp folders of earlier runs into the same target that were killed before they could
/// commit or clean up (kill -9, SIGTERM): `.NAME.tmp-PID` whose process is gone. Where the
/// platform cannot say whether a process lives, they are left alone.
fn remove_stale_temporaries(parent: &Path, name: &str) {
    let prefix = format!(".{name}.tmp-");
    let Ok(entries) = fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let file_name = e.file_name().to_string_lossy().to_string();
        let Some(pid) = file_name
            .strip_prefix(&prefix)
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && process_alive(pid) == Some(false) {
            let _ = fs::remove_dir_all(e.path());
        }
    }
}

fn process_alive(pid: u32) -> Option<bool> {
    if cfg!(target_os = "linux") {
        Some(Path::new("/proc").join(pid.to_string()).exists())
    } else {
        None
    }
}

impl Drop for OutDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.tmp);
        }
    }
}

fn io(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::file(path, e.to_string())
}

fn rgb_image(side: usize, rgb: Vec<u8>) -> Result<RgbImage> {
    RgbImage::from_raw(side as u32, side as u32, rgb)
        .ok_or_else(|| Error::Invalid("image buffer of the wrong size".into()))
}

fn save_png(path: &Path, side: usize, rgb: Vec<u8>) -> Result<()> {
    rgb_image(side, rgb)?.save(path).map_err(|e| io(path, e))
}

/// 50 % blend of the decoded active region on x0, so the region is seen in context.
fn overlay(x0: &[u8], region: &[u8]) -> Vec<u8> {
    x0.iter()
        .zip(region)
        .map(|(&a, &b)| ((a as u16 + b as u16) / 2) as u8)
        .collect()
}

fn save_gif(path: &Path, side: usize, frames: &[Vec<u8>]) -> Result<()> {
    let file = fs::File::create(path).map_err(|e| io(path, e))?;
    let mut enc = GifEncoder::new(file);
    enc.set_repeat(Repeat::Infinite).map_err(|e| io(path, e))?;
    for rgb in frames {
        let rgba: Vec<u8> = rgb
            .chunks(3)
            .flat_map(|p| [p[0], p[1], p[2], 255])
            .collect();
        let img = RgbaImage::from_raw(side as u32, side as u32, rgba)
            .ok_or_else(|| Error::Invalid("gif frame of the wrong size".into()))?;
        let frame = Frame::from_parts(img, 0, 0, Delay::from_numer_denom_ms(250, 1));
        enc.encode_frame(frame).map_err(|e| io(path, e))?;
    }
    Ok(())
}

/// `actions.json`: sample 0's six rows at the top, every sample under `samples`.
pub fn actions_json(plan: &Plan) -> Value {
    let k = plan.actions.shape[0];
    let rows: Vec<_> = (0..k).map(|i| plan.action_rows(i)).collect();
    json!({
        "dimensions": ACTION_NAMES,
        "units": ACTION_UNITS,
        "frame": "action i moves frame i to frame i+1 (frame 0 = x0)",
        "actions": rows[0],
        "samples": rows,
    })
}

/// Side of the enlarged views (`*_large.*`): the models' 64 px pictures are thumbnails.
const LARGE_SIDE: usize = 256;

/// Nearest-neighbour enlargement by the integer factor that brings `side` closest to
/// [`LARGE_SIDE`] (at least 1), so every model pixel stays a sharp square.
fn enlarge(side: usize, rgb: &[u8]) -> (usize, Vec<u8>) {
    let f = (LARGE_SIDE / side.max(1)).max(1);
    let big = side * f;
    let mut out = Vec::with_capacity(big * big * 3);
    for y in 0..big {
        for x in 0..big {
            let i = ((y / f) * side + x / f) * 3;
            out.extend_from_slice(&rgb[i..i + 3]);
        }
    }
    (big, out)
}

fn write_images(dir: &Path, plan: &Plan, k: usize) -> Result<()> {
    let side = plan.x0.shape[3];
    let x0 = tensor_to_rgb(&plan.x0, 0);
    let region = tensor_to_rgb(&plan.active_region_image, k);
    let blended = overlay(&x0, &region);
    let (big, large) = enlarge(side, &blended);
    save_png(&dir.join("active_region_overlay_large.png"), big, large)?;
    save_png(&dir.join("active_region_overlay.png"), side, blended)?;
    save_png(&dir.join("active_region.png"), side, region)?;
    if let Some(frames) = &plan.frames {
        let fdir = dir.join("frames");
        fs::create_dir_all(&fdir).map_err(|e| io(&fdir, e))?;
        let mut gif = vec![x0];
        for i in 0..HORIZON {
            let rgb = tensor_to_rgb(frames, k * HORIZON + i);
            save_png(&fdir.join(format!("{:02}.png", i + 1)), side, rgb.clone())?;
            gif.push(rgb);
        }
        let large: Vec<Vec<u8>> = gif.iter().map(|f| enlarge(side, f).1).collect();
        save_gif(
            &dir.join("plan_large.gif"),
            enlarge(side, &gif[0]).0,
            &large,
        )?;
        save_gif(&dir.join("plan.gif"), side, &gif)?;
    }
    Ok(())
}

fn write_latents(path: &Path, plan: &Plan) -> Result<()> {
    let entries = [
        ("x0", &plan.z0),
        ("active_region", &plan.active_region),
        ("plan", &plan.latents),
    ];
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = entries
        .iter()
        .map(|(k, t)| {
            let b = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (k.to_string(), t.shape.clone(), b)
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(k, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::tensor::Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| io(path, e))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::tensor::serialize_to_file(views, None, path).map_err(|e| io(path, e))
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| io(path, e))?;
    fs::write(path, text + "\n").map_err(|e| io(path, e))
}

/// Writes every plan file but `report.json` into `dir`.
pub fn write_plan(dir: &Path, plan: &Plan) -> Result<()> {
    fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    write_images(dir, plan, 0)?;
    for k in 1..plan.actions.shape[0] {
        let sub = dir.join(format!("sample_{k}"));
        fs::create_dir_all(&sub).map_err(|e| io(&sub, e))?;
        write_images(&sub, plan, k)?;
    }
    write_json(&dir.join("actions.json"), &actions_json(plan))?;
    write_latents(&dir.join("latents.safetensors"), plan)
}

pub fn write_report(dir: &Path, report: &Value) -> Result<()> {
    write_json(&dir.join("report.json"), report)
}

/// Reads a PNG (or any format the `image` build decodes) as RGB8 at `side` x `side`; another
/// size is resized (bilinear, aspect not kept) and a notice is returned.
pub fn read_image(path: &Path, side: usize) -> Result<(Vec<u8>, Option<String>)> {
    if !path.exists() {
        return Err(Error::file(path, "image file not found"));
    }
    let img = image::open(path)
        .map_err(|e| Error::file(path, format!("cannot read the image: {e}")))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    if (w as usize, h as usize) == (side, side) {
        return Ok((img.into_raw(), None));
    }
    let resized = image::imageops::resize(
        &img,
        side as u32,
        side as u32,
        image::imageops::FilterType::Triangle,
    );
    let note = format!(
        "note: {} is {w}x{h}; resized to the models' {side}x{side} (bilinear, aspect not kept)",
        path.display()
    );
    Ok((resized.into_raw(), Some(note)))
}

//! Files: episodes in (tolerating a missing ground truth), PNGs out (atomically), and the import
//! paths for external trackers (.npy / safetensors) and segmenters (PNG masks).

use super::clip::Clip;
use super::trajectories::{tracks_from_tn, Tracks};
use crate::error::{Error, Result};
use crate::sim::dataset::{write_atomic, EpisodeMeta};
use safetensors::tensor::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};

/// One episode as the labeller needs it.
pub struct LabelInput {
    pub path: PathBuf,
    pub clip: Clip,
    pub family: String,
    pub gt: Option<Vec<u8>>,
}

/// Reads `frames` (u8 [T, H, W, 3]), the `episode` metadata and, when present, `active_mask`.
pub fn load_episode(path: &Path) -> Result<LabelInput> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::file(path, format!("not a safetensors episode: {e}")))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| Error::file(path, format!("not a safetensors episode: {e}")))?;
    let family = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("episode"))
        .and_then(|j| serde_json::from_str::<EpisodeMeta>(j).ok())
        .map(|m| m.family_variant.split('/').next().unwrap_or("").to_string())
        .unwrap_or_else(|| "unknown".into());
    let f = st
        .tensor("frames")
        .map_err(|e| Error::file(path, format!("tensor `frames`: {e}")))?;
    let s = f.shape();
    if f.dtype() != Dtype::U8 || s.len() != 4 || s[3] != 3 {
        return Err(Error::file(
            path,
            format!(
                "`frames` must be U8 [T, H, W, 3], found {:?} {s:?}",
                f.dtype()
            ),
        ));
    }
    let clip = Clip::new(path, f.data().to_vec(), s[0], s[1], s[2])?;
    let gt = match st.tensor("active_mask") {
        Ok(m) if m.shape() == [clip.h, clip.w] && m.dtype() == Dtype::U8 => Some(m.data().to_vec()),
        Ok(m) => {
            return Err(Error::file(
                path,
                format!(
                    "`active_mask` {:?} does not match the {}x{} frames",
                    m.shape(),
                    clip.h,
                    clip.w
                ),
            ))
        }
        Err(_) => None,
    };
    Ok(LabelInput {
        path: path.to_path_buf(),
        clip,
        family,
        gt,
    })
}

/// Episode files of a dataset folder, sorted.
pub fn episode_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::file(dir, format!("cannot list: {e}")))?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    v.sort();
    Ok(v)
}

/// `<dir>/<stem>.<suffix>` beside the episode, or in `dir` when given.
pub fn output_path(episode: &Path, dir: Option<&Path>, suffix: &str) -> PathBuf {
    let stem = episode.file_stem().unwrap_or_default().to_string_lossy();
    let dir = dir
        .map(Path::to_path_buf)
        .or_else(|| episode.parent().map(Path::to_path_buf))
        .unwrap_or_default();
    dir.join(format!("{stem}.{suffix}"))
}

pub fn write_png_rgb(path: &Path, w: usize, h: usize, rgb: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w as u32, h as u32, rgb)
        .ok_or_else(|| Error::file(path, "image buffer does not match its size"))?;
    encode(path, image::DynamicImage::ImageRgb8(img))
}

pub fn write_png_mask(path: &Path, w: usize, h: usize, mask: &[u8]) -> Result<()> {
    let data = mask.iter().map(|&m| if m != 0 { 255 } else { 0 }).collect();
    let img = image::GrayImage::from_raw(w as u32, h as u32, data)
        .ok_or_else(|| Error::file(path, "mask buffer does not match its size"))?;
    encode(path, image::DynamicImage::ImageLuma8(img))
}

fn encode(path: &Path, img: image::DynamicImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::file(path, format!("cannot encode PNG: {e}")))?;
    write_atomic(path, &bytes)
}

/// o = x0 * M + white * (1 - M).
pub fn active_image(clip: &Clip, mask: &[u8]) -> Vec<u8> {
    let x0 = clip.frame(0);
    (0..clip.h * clip.w * 3)
        .map(|k| if mask[k / 3] != 0 { x0[k] } else { 255 })
        .collect()
}

/// A minimal .npy reader: little-endian f4/f8/u1/b1, C order. Returns (shape, values).
pub fn read_npy(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let b = std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    let bad = |m: &str| Error::file(path, format!("not a supported .npy: {m}"));
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err(bad("missing magic"));
    }
    let (hlen, start) = if b[6] == 1 {
        (u16::from_le_bytes([b[8], b[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
    };
    let header = std::str::from_utf8(
        b.get(start..start + hlen)
            .ok_or_else(|| bad("short header"))?,
    )
    .map_err(|_| bad("header is not text"))?;
    if header.contains("'fortran_order': True") {
        return Err(bad("Fortran order"));
    }
    let descr = header
        .split("'descr':")
        .nth(1)
        .and_then(|s| s.split('\'').nth(1))
        .ok_or_else(|| bad("no descr"))?;
    let shape: Vec<usize> = header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split('(').nth(1))
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("no shape"))?
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().map_err(|_| bad("bad shape")))
        .collect::<Result<_>>()?;
    let data = &b[start + hlen..];
    let n: usize = shape.iter().product();
    let vals: Vec<f32> = match descr {
        "<f4" => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        "<f8" => data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
            .collect(),
        "|u1" | "|b1" => data.iter().map(|&v| v as f32).collect(),
        d => return Err(bad(&format!("dtype {d}"))),
    };
    if vals.len() < n {
        return Err(bad("truncated data"));
    }
    Ok((shape, vals[..n].to_vec()))
}

/// Imported tracks for one episode. A `.npy` file holds [T, N, 2] for a one-episode dataset
/// (visibility from `<file stem>.vis.npy` beside it if present); a `.safetensors` file holds
/// `<episode stem>/tracks` [T, N, 2] and optionally `<episode stem>/visibility` [T, N] per episode.
pub fn import_tracks(file: &Path, episode: &Path) -> Result<Tracks> {
    let stem = episode
        .file_stem()
        .unwrap_or_default()
        .to_string_lossy()
        .to_string();
    let (shape, xy, vis) = if file.extension().is_some_and(|e| e == "npy") {
        let (shape, xy) = read_npy(file)?;
        let vpath = file.with_extension("vis.npy");
        let vis = if vpath.exists() {
            Some(read_npy(&vpath)?.1)
        } else {
            None
        };
        (shape, xy, vis)
    } else {
        let bytes =
            std::fs::read(file).map_err(|e| Error::file(file, format!("cannot read: {e}")))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| Error::file(file, format!("not safetensors: {e}")))?;
        let t = st
            .tensor(&format!("{stem}/tracks"))
            .map_err(|e| Error::file(file, format!("tensor `{stem}/tracks`: {e}")))?;
        let xy = st_f32(file, &t)?;
        let vis = match st.tensor(&format!("{stem}/visibility")) {
            Ok(v) => Some(st_f32(file, &v)?),
            Err(_) => None,
        };
        (t.shape().to_vec(), xy, vis)
    };
    if shape.len() != 3 || shape[2] != 2 {
        return Err(Error::file(
            file,
            format!("tracks must be [T, N, 2], found {shape:?}"),
        ));
    }
    tracks_from_tn(file, &xy, vis.as_deref(), shape[0], shape[1])
}

fn st_f32(file: &Path, t: &safetensors::tensor::TensorView) -> Result<Vec<f32>> {
    let d = t.data();
    Ok(match t.dtype() {
        Dtype::F32 => d
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::U8 | Dtype::BOOL => d.iter().map(|&v| v as f32).collect(),
        other => return Err(Error::file(file, format!("unsupported dtype {other:?}"))),
    })
}

/// Imported segments for one episode: every PNG in `dir` whose name starts with the episode's
/// stem (`<stem>.png`, `<stem>_3.png`, ...); each distinct nonzero value of each file is one
/// segment (so both SAM's per-mask files and one label image work). Later files win overlaps.
/// Returns row-major labels, 0 = no segment.
pub fn import_masks(dir: &Path, episode: &Path, h: usize, w: usize) -> Result<Vec<u32>> {
    let stem = episode
        .file_stem()
        .unwrap_or_default()
        .to_string_lossy()
        .to_string();
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::file(dir, format!("cannot list: {e}")))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().unwrap_or_default().to_string_lossy();
            n.starts_with(&stem) && n.ends_with(".png")
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::file(
            dir,
            format!("no mask PNG for episode `{stem}`"),
        ));
    }
    let mut labels = vec![0u32; h * w];
    for (k, f) in files.iter().enumerate() {
        let img = image::open(f)
            .map_err(|e| Error::file(f, format!("cannot read PNG: {e}")))?
            .to_luma8();
        if img.width() as usize != w || img.height() as usize != h {
            return Err(Error::file(
                f,
                format!(
                    "mask is {}x{}, frames are {w}x{h}",
                    img.width(),
                    img.height()
                ),
            ));
        }
        for (i, &v) in img.as_raw().iter().enumerate() {
            if v != 0 {
                labels[i] = ((k as u32 + 1) << 8) | v as u32;
            }
        }
    }
    Ok(labels)
}

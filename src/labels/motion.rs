//! Region-level motion: which way each x0 colour region went in every frame, from the GPU
//! search of [`RegionMatch`], and how grid points inside a region inherit that motion.
//!
//! Selection rests on this rather than on per-point patch tracking: an object's region either
//! stays (its pixels still show its colour in place: frame differencing against x0) or leaves and
//! reappears elsewhere with the same colour and shape (colour-consistent motion).

use super::clip::Clip;
use super::trajectories::Tracks;
use crate::ops::region_match::{RegionMatch, TABLE_COLS};

/// Most regions matched per clip; the table is padded to this so one compiled graph serves every
/// clip of a shape. Larger regions win when a scene has more.
pub const MAX_REGIONS: usize = 64;
/// Fraction of a region's sampled pixels that must line up at a displacement for the region to
/// count as seen there. Lower than the in-place fraction: a placed object is often rotated to
/// fit its slot or box, and only its core then overlaps its x0 shape (the destination must also
/// have changed from x0, which keeps look-alikes out at this level).
const SEEN_FRACTION: f32 = 0.35;

/// Candidate regions (dense ids from the caller) packed for [`RegionMatch`].
#[derive(Debug, Clone)]
pub struct RegionTable {
    /// Dense region id of each table row.
    pub rows: Vec<usize>,
    /// Labels [H, W] as the kernel reads them: 0 = not a candidate, row + 1 otherwise.
    pub labels: Vec<f32>,
    /// [MAX_REGIONS, TABLE_COLS], colours in [0, 1].
    pub table: Vec<f32>,
    /// Sampled pixels per row (what a perfect match counts).
    pub sampled: Vec<usize>,
}

/// Packs `candidates` (dense ids, largest first) with their x0 mean colours (0-255).
pub fn region_table(
    ids: &[usize],
    w: usize,
    candidates: &[usize],
    colours: &[[f32; 3]],
    op: &RegionMatch,
) -> RegionTable {
    let rows: Vec<usize> = candidates.iter().copied().take(MAX_REGIONS).collect();
    let mut row_of = vec![usize::MAX; colours.len()];
    rows.iter().enumerate().for_each(|(r, &c)| row_of[c] = r);
    let mut bbox = vec![[usize::MAX, usize::MAX, 0, 0]; rows.len()];
    let mut labels = vec![0.0f32; ids.len()];
    for (i, &c) in ids.iter().enumerate() {
        let r = row_of[c];
        if r == usize::MAX {
            continue;
        }
        labels[i] = (r + 1) as f32;
        let (x, y) = (i % w, i / w);
        let b = &mut bbox[r];
        *b = [b[0].min(x), b[1].min(y), b[2].max(x + 1), b[3].max(y + 1)];
    }
    let mut table = vec![0.0f32; MAX_REGIONS * TABLE_COLS];
    let mut sampled = vec![0; rows.len()];
    for (r, &c) in rows.iter().enumerate() {
        let b = bbox[r];
        let t = &mut table[r * TABLE_COLS..(r + 1) * TABLE_COLS];
        t[..4].copy_from_slice(&b.map(|v| v as f32));
        (0..3).for_each(|j| t[4 + j] = colours[c][j] / 255.0);
        sampled[r] = (b[1]..b[3])
            .step_by(op.step)
            .flat_map(|y| (b[0]..b[2]).step_by(op.step).map(move |x| (x, y)))
            .filter(|&(x, y)| labels[y * w + x] == (r + 1) as f32)
            .count();
    }
    RegionTable {
        rows,
        labels,
        table,
        sampled,
    }
}

/// Per row and frame: the best displacement when the region is seen, else None. `best` is the
/// [`RegionMatch`] summary [T, MAX_REGIONS, 3].
pub fn region_motions(
    best: &[f32],
    t: usize,
    tbl: &RegionTable,
    op: &RegionMatch,
) -> Vec<Vec<Option<[f32; 2]>>> {
    (0..tbl.rows.len())
        .map(|r| {
            let per: Vec<Option<[f32; 2]>> = (0..t)
                .map(|f| {
                    let k = 3 * (f * MAX_REGIONS + r);
                    seen_at(&best[k..k + 3], op, tbl.sampled[r])
                })
                .collect();
            settle(per)
        })
        .collect()
}

/// The last frame decides whether a region moved: only one that left its x0 place and is seen
/// elsewhere at the end keeps its per-frame motion. Anything else is static throughout, so
/// transient look-alikes (the arm's passing shadow, a region briefly hidden and matched by chance
/// elsewhere) cannot make a resting object move.
fn settle(per: Vec<Option<[f32; 2]>>) -> Vec<Option<[f32; 2]>> {
    match per.last() {
        Some(Some(d)) if *d != [0.0, 0.0] => per,
        _ => vec![Some([0.0, 0.0]); per.len()],
    }
}

/// A region that still shows in place stays, whatever else matches: scenes repeat objects of one
/// colour and shape (bowls, boxes), and a region partly covered by a newly placed object would
/// otherwise jump to an uncovered twin. `s` is (in-place count, best count, best index).
fn seen_at(s: &[f32], op: &RegionMatch, n: usize) -> Option<[f32; 2]> {
    if n == 0 {
        return None;
    }
    if s[0] >= op.still_fraction * n as f32 {
        return Some([0.0, 0.0]);
    }
    if s[1] < SEEN_FRACTION * n as f32 {
        return None;
    }
    let [x, y] = op.displacement(s[2] as usize);
    Some([x as f32, y as f32])
}

/// Points inside a matched region take its motion (position = x0 position + displacement, seen
/// when the region is); other points keep what the point tracker found.
pub fn inherit(
    tracks: &mut Tracks,
    clip: &Clip,
    tbl: &RegionTable,
    motions: &[Vec<Option<[f32; 2]>>],
) {
    for i in 0..tracks.n {
        let p = tracks.at(i, 0);
        let (x, y) = (p[0].round() as usize, p[1].round() as usize);
        if x >= clip.w || y >= clip.h {
            continue;
        }
        let r = tbl.labels[y * clip.w + x] as usize;
        if r == 0 {
            continue;
        }
        for (f, m) in motions[r - 1].iter().enumerate().take(tracks.t).skip(1) {
            let k = i * tracks.t + f;
            match *m {
                Some(d) => {
                    tracks.xy[k] = [p[0] + d[0], p[1] + d[1]];
                    tracks.vis[k] = true;
                }
                None => tracks.vis[k] = false,
            }
        }
    }
}

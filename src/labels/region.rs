//! From moving points and x0's regions to the active-region mask: keep regions the moving points
//! prompt, drop the table, shadows and the robot arm, then claim the objects' anti-aliased rims.
//!
//! The arm is recognised from the video alone: it enters across the image border and moves, so a
//! prompted region touching the border is arm, and prompted regions joined to it that share its
//! grey appearance (the suction cup) are arm too. Object ids are never read here.

use super::clip::Clip;

/// Per-channel colour distance (0-255) within which a region joined to the arm counts as arm.
const ARM_COLOUR: f32 = 48.0;
/// Regions larger than this fraction of the image are background, whatever the points say.
const MAX_AREA: f32 = 0.25;
/// Fraction of a region's grid points that must move for the region to be prompted.
const MOVING_FRACTION: f32 = 0.3;

#[derive(Debug, Clone, Default)]
struct Region {
    area: usize,
    rgb: [f32; 3],
    border: bool,
    seeds: usize,
    moving: usize,
}

/// The mask and what was dropped as arm (for the viz).
#[derive(Debug, Clone)]
pub struct RegionMask {
    pub mask: Vec<u8>,
    pub arm: Vec<u8>,
}

/// Smallest region matched for motion, in pixels at the 64 x 64 reference (scaled by area):
/// smaller ones are anti-aliased rims, which [`claim_rims`] handles.
const MIN_MATCH_AREA: f32 = 3.0;

/// x0's regions ready for motion matching.
#[derive(Debug, Clone)]
pub struct Candidates {
    /// Dense region id per pixel.
    pub ids: Vec<usize>,
    /// Mean x0 colour (0-255) per dense id.
    pub colours: Vec<[f32; 3]>,
    /// Dense ids worth matching (not the table, a shadow, a rim or background), largest first.
    pub ids_to_match: Vec<usize>,
    /// Dense id of the table (the largest region).
    pub table: usize,
}

/// Regions of x0 that could be a moved object.
pub fn candidates(clip: &Clip, labels: &[u32]) -> Candidates {
    let (ids, k) = dense_ids(labels);
    let regions = stats(clip, &ids, k, &[], &[]);
    let ok = object_like(&regions, &ids, clip.h, clip.w);
    let mut keep: Vec<usize> = (0..k).filter(|&c| ok[c]).collect();
    keep.sort_by_key(|&c| std::cmp::Reverse(regions[c].area));
    Candidates {
        ids,
        colours: regions.iter().map(|g| g.rgb).collect(),
        ids_to_match: keep,
        table: (0..k).max_by_key(|&c| regions[c].area).unwrap_or(0),
    }
}

/// Regions that could be an object: not the table (the largest region), not background-sized,
/// not an anti-aliased rim, not a cast shadow. Only these can be prompted, so motion seen on
/// anything else (the tracker following a passing shadow) never selects it.
fn object_like(regions: &[Region], ids: &[usize], h: usize, w: usize) -> Vec<bool> {
    let k = regions.len();
    let table = (0..k).max_by_key(|&c| regions[c].area).unwrap_or(0);
    let limit = (MAX_AREA * (h * w) as f32) as usize;
    let min = MIN_MATCH_AREA * (h * w) as f32 / (AREA_REFERENCE as f32);
    let shadowed = shadows_on_neighbours(regions, ids, h, w);
    (0..k)
        .map(|c| {
            let g = &regions[c];
            c != table
                && g.area <= limit
                && g.area as f32 >= min
                && !shadowed[c]
                && !is_shadow(g.rgb, regions[table].rgb)
        })
        .collect()
}

/// Regions that are a darkened copy of a larger neighbour: shadows cast inside bowls and onto
/// objects. They change whenever anything passes over them, so they are never matched.
fn shadows_on_neighbours(regions: &[Region], ids: &[usize], h: usize, w: usize) -> Vec<bool> {
    let mut out = vec![false; regions.len()];
    for (a, b) in adjacency(ids, h, w) {
        for (s, o) in [(a, b), (b, a)] {
            if regions[o].area > regions[s].area && is_shadow(regions[s].rgb, regions[o].rgb) {
                out[s] = true;
            }
        }
    }
    out
}

/// The area [`MIN_MATCH_AREA`] is stated at (64 x 64, the suite's default size).
const AREA_REFERENCE: usize = 64 * 64;

fn dense_ids(labels: &[u32]) -> (Vec<usize>, usize) {
    let mut map = std::collections::HashMap::new();
    let ids = labels
        .iter()
        .map(|l| {
            let k = map.len();
            *map.entry(*l).or_insert(k)
        })
        .collect();
    (ids, map.len())
}

fn stats(
    clip: &Clip,
    ids: &[usize],
    k: usize,
    points: &[[f32; 2]],
    moving: &[bool],
) -> Vec<Region> {
    let (h, w) = (clip.h, clip.w);
    let mut r = vec![Region::default(); k];
    for (i, &c) in ids.iter().enumerate() {
        let g = &mut r[c];
        g.area += 1;
        let px = clip.x0_rgb(i);
        (0..3).for_each(|j| g.rgb[j] += px[j]);
        let (x, y) = (i % w, i / w);
        g.border |= x == 0 || y == 0 || x + 1 == w || y + 1 == h;
    }
    for g in &mut r {
        g.rgb.iter_mut().for_each(|v| *v /= g.area.max(1) as f32);
    }
    for (p, &m) in points.iter().zip(moving) {
        let (x, y) = (p[0].round() as usize, p[1].round() as usize);
        if x < w && y < h {
            let g = &mut r[ids[y * w + x]];
            g.seeds += 1;
            g.moving += m as usize;
        }
    }
    r
}

/// A darkened copy of the table colour: a cast shadow, not an object.
fn is_shadow(c: [f32; 3], table: [f32; 3]) -> bool {
    let tt: f32 = table.iter().map(|v| v * v).sum();
    let k = c.iter().zip(&table).map(|(a, b)| a * b).sum::<f32>() / tt.max(1.0);
    let resid = (0..3)
        .map(|j| (c[j] - k * table[j]).abs())
        .fold(0.0, f32::max);
    (0.2..0.97).contains(&k) && resid < 8.0
}

fn colour_dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    (0..3).map(|j| (a[j] - b[j]).abs()).fold(0.0, f32::max)
}

/// Region adjacency (4-neighbour) as sorted pairs.
fn adjacency(ids: &[usize], h: usize, w: usize) -> std::collections::HashSet<(usize, usize)> {
    let mut adj = std::collections::HashSet::new();
    for y in 0..h {
        for x in 0..w {
            let a = ids[y * w + x];
            for (nx, ny) in [(x + 1, y), (x, y + 1)] {
                if nx < w && ny < h {
                    let b = ids[ny * w + nx];
                    if a != b {
                        adj.insert((a.min(b), a.max(b)));
                    }
                }
            }
        }
    }
    adj
}

/// Prompted regions minus table, shadows and arm, plus rims. `labels` are x0 regions (any ids,
/// row-major), `points` the grid in x0, `moving` which of them moved.
pub fn active_mask(
    clip: &Clip,
    labels: &[u32],
    points: &[[f32; 2]],
    moving: &[bool],
) -> RegionMask {
    let (h, w) = (clip.h, clip.w);
    let (ids, k) = dense_ids(labels);
    let regions = stats(clip, &ids, k, points, moving);
    let table = (0..k).max_by_key(|&c| regions[c].area).unwrap_or(0);
    let ok = object_like(&regions, &ids, h, w);
    let prompted: Vec<bool> = regions
        .iter()
        .enumerate()
        .map(|(c, g)| ok[c] && g.moving > 0 && g.moving as f32 >= MOVING_FRACTION * g.seeds as f32)
        .collect();
    let arm = arm_regions(&regions, &prompted, table, &ids, h, w);
    let keep: Vec<bool> = (0..k).map(|c| prompted[c] && !arm[c]).collect();
    let mut mask: Vec<u8> = ids.iter().map(|&c| keep[c] as u8).collect();
    claim_rims(clip, &mut mask, &ids, &regions);
    RegionMask {
        mask,
        arm: ids.iter().map(|&c| arm[c] as u8).collect(),
    }
}

/// Arm: any non-table region on the border with a moving point (the link may have too few moving
/// points to be prompted itself), grown through prompted neighbours of arm-like colour.
fn arm_regions(
    regions: &[Region],
    prompted: &[bool],
    table: usize,
    ids: &[usize],
    h: usize,
    w: usize,
) -> Vec<bool> {
    let k = regions.len();
    let mut arm: Vec<bool> = (0..k)
        .map(|c| c != table && regions[c].border && regions[c].moving > 0)
        .collect();
    let adj = adjacency(ids, h, w);
    loop {
        let mut grew = false;
        for &(a, b) in &adj {
            for (x, y) in [(a, b), (b, a)] {
                if arm[x]
                    && !arm[y]
                    && prompted[y]
                    && colour_dist(regions[x].rgb, regions[y].rgb) <= ARM_COLOUR
                {
                    arm[y] = true;
                    grew = true;
                }
            }
        }
        if !grew {
            return arm;
        }
    }
}

/// Adds pixels next to the mask whose colour is nearer the adjacent object's than the colour on
/// their far side: the renderer's anti-aliased rim, which the ground truth counts as object when
/// the pixel centre is inside.
fn claim_rims(clip: &Clip, mask: &mut [u8], ids: &[usize], regions: &[Region]) {
    let (h, w) = (clip.h, clip.w);
    let orig = mask.to_vec();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if orig[i] != 0 {
                continue;
            }
            let nb = neighbours8(x, y, w, h);
            let Some(obj) = nb
                .iter()
                .flatten()
                .find(|&&j| orig[j] != 0 && (j % w == x || j / w == y))
            else {
                continue;
            };
            let o = regions[ids[*obj]].rgb;
            let c = clip.x0_rgb(i);
            let far = nb
                .iter()
                .flatten()
                .filter(|&&j| orig[j] == 0)
                .map(|&j| clip.x0_rgb(j))
                .max_by(|a, b| colour_dist(*a, o).total_cmp(&colour_dist(*b, o)));
            if let Some(b) = far {
                if sq_dist(c, o) < sq_dist(c, b) {
                    mask[i] = 1;
                }
            }
        }
    }
}

fn sq_dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    (0..3).map(|j| (a[j] - b[j]).powi(2)).sum()
}

fn neighbours8(x: usize, y: usize, w: usize, h: usize) -> [Option<usize>; 8] {
    let mut out = [None; 8];
    let mut k = 0;
    for dy in -1i64..=1 {
        for dx in -1i64..=1 {
            if dx == 0 && dy == 0 {
                continue;
            }
            let (nx, ny) = (x as i64 + dx, y as i64 + dy);
            if nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h {
                out[k] = Some(ny as usize * w + nx as usize);
            }
            k += 1;
        }
    }
    out
}

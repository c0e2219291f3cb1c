//! Synthetic ScanNetPR: procedural indoor rooms scanned by a virtual depth camera and written in
//! exactly the ScanNetPR layout, so that every command that reads ScanNetPR runs on them.
//!
//! - A room is an axis-aligned rectangle or L-shape (3.5-8 m a side, 2.4-3 m high) with walls,
//!   floor, ceiling, doors, windows (with curtains), pictures, and furniture of its room type
//!   (bedroom, living room, office, kitchen, bathroom) drawn from one shared catalogue with the
//!   NYU40 labels of SPEC.md. Colours and textures come from shared palettes (wood stripes, floor
//!   tiles, fabrics, ...), so rooms differ by arrangement, not by a global colour.
//! - Everything is a box, so a frame is rendered by ray-casting one ray per pixel of a
//!   120 x 90 depth image (58 degree horizontal field of view, like ScanNet's depth camera, range
//!   4.5 m): visibility is exact, with no point-splatting holes.
//! - Keyframes are made as ScanNetPR's were: camera poses every 0.15 m along a trajectory through
//!   the free floor, the visible points (with depth noise growing with range, colour noise,
//!   grazing-angle dropout and missing blobs), coloured through the camera's auto exposure and
//!   white balance (each frame's brightness pulled towards a target, so a surface's colour
//!   changes with what else is in view, as in ScanNet's RGB frames, and a raw colour histogram
//!   is no longer a near-exact place signature), cropped to a 2 m sphere around their centroid,
//!   grid-subsampled at 0.04 m; a frame is kept when its world centroid or the camera moved more
//!   than 0.7 m since the last keyframe.
//! - Rooms are split about 60/20/20 into train/val/test, or into as many val and test rooms as
//!   asked for (each split gets at least one room when there are 3 or more; with fewer, every
//!   room is in train and the last one is also val and test). Train rooms are scanned
//!   `scans_per_room` times along different trajectories (with small furniture moves and
//!   exposure changes between scans, as when a real room is rescanned); val and test rooms are
//!   scanned once, as in ScanNet v2's benchmark test split, where the "same scan" rule of the
//!   protocol would otherwise count revisits of the room as errors (with two scans per val
//!   room, half the correct-looking answers would be the other scan, and the val recall that
//!   training reports would not predict the test recall).
//! - Deterministic: one seed gives the same bytes on every machine (each scan draws from its own
//!   forked generator, so threads do not change the output).

use crate::cpu::voxel::grid_subsample;
use crate::data::npy::write_atomic;
use crate::data::ply::write_ply;
use crate::data::scannetpr::{write_pose, Split};
use crate::data::Cloud;
use crate::rng::Rng;
use crate::{Error, Result};
use std::path::Path;

/// Grid of the keyframe clouds, metres (SPEC.md section 2, level 0).
pub const KEYFRAME_GRID: f32 = 0.04;
/// Radius of the crop around the visible points' centroid, metres.
pub const CROP_RADIUS: f32 = 2.0;
/// Motion of the centroid or the camera that makes a new keyframe, metres.
pub const KEYFRAME_MOTION: f64 = 0.7;

const IMAGE_W: usize = 120;
const IMAGE_H: usize = 90;
const HFOV_DEG: f32 = 58.0;
const MAX_DEPTH: f32 = 4.5;
const STEP: f32 = 0.15;
const MIN_POINTS: usize = 300;

/// NYU40 labels used by the generator.
pub mod label {
    #![allow(missing_docs)]
    pub const WALL: i32 = 1;
    pub const FLOOR: i32 = 2;
    pub const CABINET: i32 = 3;
    pub const BED: i32 = 4;
    pub const CHAIR: i32 = 5;
    pub const SOFA: i32 = 6;
    pub const TABLE: i32 = 7;
    pub const DOOR: i32 = 8;
    pub const WINDOW: i32 = 9;
    pub const BOOKSHELF: i32 = 10;
    pub const PICTURE: i32 = 11;
    pub const COUNTER: i32 = 12;
    pub const DESK: i32 = 14;
    pub const CURTAIN: i32 = 16;
    pub const CEILING: i32 = 22;
    pub const REFRIGERATOR: i32 = 24;
    pub const SHOWER_CURTAIN: i32 = 28;
    pub const TOILET: i32 = 33;
    pub const SINK: i32 = 34;
    pub const BATHTUB: i32 = 36;
    pub const OTHER_FURNITURE: i32 = 39;
}

/// Every label the generator writes (the 20 classes plus the ignored ceiling).
pub const LABELS: [i32; 21] = [
    1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 22, 24, 28, 33, 34, 36, 39,
];

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    /// Number of rooms.
    pub rooms: usize,
    /// Scans of each train room (val and test rooms are scanned once).
    pub scans_per_room: usize,
    /// Keyframes per scan at most (fewer when the trajectory ends first).
    pub keyframes_per_scan: usize,
    /// Seed of everything.
    pub seed: u64,
    /// Val rooms (`None`: 20% of the rooms, at least one).
    pub val_rooms: Option<usize>,
    /// Test rooms (`None`: 20% of the rooms, at least one).
    pub test_rooms: Option<usize>,
    /// Remove the `scans/` folder (and the neighbour-limit calibration) an earlier run left in
    /// the output first. Without it a non-empty `scans/` is an error, so that no stale keyframe
    /// mixes into the new set.
    pub replace: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            rooms: 8,
            scans_per_room: 3,
            keyframes_per_scan: 20,
            seed: 0,
            val_rooms: None,
            test_rooms: None,
            replace: false,
        }
    }
}

/// What [`generate`] wrote.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SynthSummary {
    /// Scene names per split (train, val, test).
    pub scenes: [Vec<String>; 3],
    /// Keyframes per split (train, val, test).
    pub keyframes: [usize; 3],
    /// Mean points per keyframe cloud.
    pub mean_points: f64,
}

// ---------------------------------------------------------------------------------------------
// Materials

/// Surface texture, a function of the position on the face.
#[derive(Clone, Copy, Debug)]
enum Pattern {
    Plain,
    /// Wood-like stripes along the face's first axis.
    Stripes {
        period: f32,
        amp: f32,
    },
    /// Tiles.
    Checker {
        period: f32,
        amp: f32,
    },
    /// Soft blotches (fabric, carpet).
    Blotch {
        scale: f32,
        amp: f32,
    },
}

#[derive(Clone, Copy, Debug)]
struct Material {
    base: [f32; 3],
    pattern: Pattern,
}

const fn m(r: f32, g: f32, b: f32, pattern: Pattern) -> Material {
    Material {
        base: [r, g, b],
        pattern,
    }
}

const PLAIN: Pattern = Pattern::Plain;
const WOOD: Pattern = Pattern::Stripes {
    period: 0.05,
    amp: 0.12,
};
const TILE: Pattern = Pattern::Checker {
    period: 0.3,
    amp: 0.08,
};
const FABRIC: Pattern = Pattern::Blotch {
    scale: 6.0,
    amp: 0.1,
};

/// Shared palettes: every room draws from the same lists.
const WALLS: &[Material] = &[
    m(0.86, 0.85, 0.80, PLAIN),
    m(0.82, 0.76, 0.64, PLAIN),
    m(0.70, 0.72, 0.74, PLAIN),
    m(0.66, 0.76, 0.82, PLAIN),
    m(0.72, 0.80, 0.68, PLAIN),
];
const FLOORS: &[Material] = &[
    m(0.55, 0.38, 0.22, WOOD),
    m(0.62, 0.62, 0.60, TILE),
    m(0.40, 0.44, 0.50, FABRIC),
    m(0.35, 0.24, 0.15, WOOD),
];
const CEILINGS: &[Material] = &[m(0.92, 0.92, 0.90, PLAIN), m(0.84, 0.84, 0.82, PLAIN)];
const WOODS: &[Material] = &[
    m(0.60, 0.42, 0.25, WOOD),
    m(0.45, 0.30, 0.18, WOOD),
    m(0.78, 0.66, 0.48, WOOD),
    m(0.25, 0.20, 0.17, WOOD),
];
const FABRICS: &[Material] = &[
    m(0.55, 0.20, 0.18, FABRIC),
    m(0.25, 0.32, 0.55, FABRIC),
    m(0.48, 0.50, 0.46, FABRIC),
    m(0.70, 0.62, 0.45, FABRIC),
    m(0.20, 0.42, 0.30, FABRIC),
];
const WHITES: &[Material] = &[
    m(0.93, 0.93, 0.93, PLAIN),
    m(0.80, 0.82, 0.84, PLAIN),
    m(0.30, 0.30, 0.32, PLAIN),
];
const GLASS: &[Material] = &[m(0.55, 0.70, 0.85, PLAIN), m(0.80, 0.86, 0.90, PLAIN)];
const ARTS: &[Material] = &[
    m(0.85, 0.55, 0.20, FABRIC),
    m(0.20, 0.50, 0.70, TILE),
    m(0.75, 0.20, 0.45, WOOD),
];

// ---------------------------------------------------------------------------------------------
// Geometry

/// An axis-aligned box with a label and a material.
#[derive(Clone, Copy, Debug)]
struct Boxy {
    lo: [f32; 3],
    hi: [f32; 3],
    label: i32,
    material: Material,
    /// Which piece of furniture the box belongs to (0 for the room's shell and wall patches).
    object: usize,
}

/// One room: its boxes and the free floor the camera may walk on.
#[derive(Clone, Debug)]
struct Room {
    boxes: Vec<Boxy>,
    /// Interior rectangles (the L-shape is two); the camera stays inside them.
    free: Vec<([f32; 2], [f32; 2])>,
    height: f32,
}

fn pick(rng: &mut Rng, palette: &[Material]) -> Material {
    palette[rng.below(palette.len())]
}

fn bx(lo: [f32; 3], hi: [f32; 3], label: i32, material: Material) -> Boxy {
    Boxy {
        lo,
        hi,
        label,
        material,
        object: 0,
    }
}

/// The room types and the furniture each draws from (label, how many at most).
const ROOM_TYPES: &[&[(i32, usize)]] = &[
    // bedroom
    &[
        (label::BED, 1),
        (label::CABINET, 2),
        (label::DESK, 1),
        (label::CHAIR, 1),
        (label::OTHER_FURNITURE, 2),
    ],
    // living room
    &[
        (label::SOFA, 2),
        (label::TABLE, 1),
        (label::CHAIR, 3),
        (label::BOOKSHELF, 2),
        (label::OTHER_FURNITURE, 2),
    ],
    // office
    &[
        (label::DESK, 3),
        (label::CHAIR, 4),
        (label::BOOKSHELF, 2),
        (label::CABINET, 2),
    ],
    // kitchen
    &[
        (label::COUNTER, 2),
        (label::REFRIGERATOR, 1),
        (label::SINK, 1),
        (label::CABINET, 2),
        (label::TABLE, 1),
        (label::CHAIR, 3),
    ],
    // bathroom
    &[
        (label::TOILET, 1),
        (label::SINK, 1),
        (label::BATHTUB, 1),
        (label::SHOWER_CURTAIN, 1),
        (label::CABINET, 1),
    ],
];

/// Footprint (width along the wall, depth) of a furniture class.
fn footprint(rng: &mut Rng, class: i32) -> [f32; 2] {
    let r = |rng: &mut Rng, a: f64, b: f64| rng.range(a, b) as f32;
    match class {
        label::BED => [r(rng, 1.3, 1.8), r(rng, 1.9, 2.1)],
        label::SOFA => [r(rng, 1.5, 2.3), r(rng, 0.8, 1.0)],
        label::TABLE => [r(rng, 0.9, 1.8), r(rng, 0.7, 1.0)],
        label::CHAIR => [0.46, 0.46],
        label::DESK => [r(rng, 1.1, 1.6), r(rng, 0.55, 0.75)],
        label::CABINET => [r(rng, 0.5, 1.2), r(rng, 0.4, 0.55)],
        label::BOOKSHELF => [r(rng, 0.7, 1.2), r(rng, 0.3, 0.4)],
        label::COUNTER => [r(rng, 1.4, 2.6), 0.62],
        label::REFRIGERATOR => [0.72, 0.70],
        label::SINK => [r(rng, 0.5, 0.8), 0.48],
        label::TOILET => [0.42, 0.68],
        label::BATHTUB => [0.75, r(rng, 1.5, 1.7)],
        label::SHOWER_CURTAIN => [1.0, 0.04],
        _ => [r(rng, 0.3, 0.9), r(rng, 0.3, 0.8)],
    }
}

/// Whether a class stands against a wall (its back to it) rather than anywhere on the floor.
fn against_wall(class: i32) -> bool {
    !matches!(class, label::TABLE | label::CHAIR | label::OTHER_FURNITURE)
}

/// The boxes of one piece of furniture in local coordinates: x along its width `w`, y from its
/// back (0) to its front (`d`), z up from the floor.
fn furniture_parts(rng: &mut Rng, class: i32, w: f32, d: f32) -> Vec<Boxy> {
    let wood = pick(rng, WOODS);
    let fabric = pick(rng, FABRICS);
    let white = pick(rng, WHITES);
    let mut v = Vec::new();
    let mut add = |lo: [f32; 3], hi: [f32; 3], mat: Material| v.push(bx(lo, hi, class, mat));
    let legs = |add: &mut dyn FnMut([f32; 3], [f32; 3], Material), h: f32, mat: Material| {
        let t = 0.05;
        for (x, y) in [(0.0, 0.0), (w - t, 0.0), (0.0, d - t), (w - t, d - t)] {
            add([x, y, 0.0], [x + t, y + t, h], mat);
        }
    };
    match class {
        label::TABLE | label::DESK => {
            let h = rng.range(0.71, 0.77) as f32;
            add([0.0, 0.0, h - 0.04], [w, d, h], wood);
            if class == label::DESK {
                add([0.0, 0.0, 0.0], [0.04, d, h - 0.04], wood);
                add([w - 0.45, 0.0, 0.0], [w, d, h - 0.04], wood);
            } else {
                legs(&mut add, h - 0.04, wood);
            }
        }
        label::CHAIR => {
            let mat = if rng.below(2) == 0 { wood } else { fabric };
            add([0.0, 0.0, 0.42], [w, d, 0.47], mat);
            add([0.0, 0.0, 0.47], [w, 0.05, 0.95], mat);
            legs(&mut add, 0.42, wood);
        }
        label::SOFA => {
            add([0.0, 0.0, 0.0], [w, d, 0.42], fabric);
            add([0.0, 0.0, 0.42], [w, 0.22, 0.85], fabric);
            add([0.0, 0.22, 0.42], [0.18, d, 0.62], fabric);
            add([w - 0.18, 0.22, 0.42], [w, d, 0.62], fabric);
        }
        label::BED => {
            add([0.0, 0.0, 0.0], [w, d, 0.3], wood);
            add([0.0, 0.06, 0.3], [w, d, 0.52], fabric);
            add([0.0, 0.0, 0.0], [w, 0.06, 1.05], wood);
            add([0.1, 0.1, 0.52], [w - 0.1, 0.45, 0.64], pick(rng, WHITES));
        }
        label::CABINET => {
            let h = rng.range(0.75, 1.9) as f32;
            add(
                [0.0, 0.0, 0.0],
                [w, d, h],
                if rng.below(2) == 0 { wood } else { white },
            );
        }
        label::BOOKSHELF => {
            let h = rng.range(1.4, 2.1) as f32;
            add([0.0, 0.0, 0.0], [w, 0.02, h], wood);
            add([0.0, 0.0, 0.0], [0.03, d, h], wood);
            add([w - 0.03, 0.0, 0.0], [w, d, h], wood);
            let shelves = 4 + rng.below(2);
            for s in 0..=shelves {
                let z = s as f32 * (h - 0.03) / shelves as f32;
                add([0.03, 0.0, z], [w - 0.03, d, z + 0.03], wood);
                // Books: a coloured block on most shelves.
                if s < shelves && rng.below(3) > 0 {
                    let bw = rng.range(0.3, 0.9) as f32 * (w - 0.06);
                    add(
                        [0.05, 0.02, z + 0.03],
                        [0.05 + bw, d - 0.05, z + 0.25],
                        pick(rng, FABRICS),
                    );
                }
            }
        }
        label::COUNTER => {
            add([0.0, 0.0, 0.0], [w, d, 0.86], white);
            add([0.0, 0.0, 0.86], [w, d + 0.02, 0.9], pick(rng, WOODS));
        }
        label::REFRIGERATOR => add([0.0, 0.0, 0.0], [w, d, rng.range(1.6, 1.9) as f32], white),
        label::SINK => {
            add([0.0, 0.0, 0.0], [w, d, 0.8], wood);
            add([0.05, 0.05, 0.8], [w - 0.05, d - 0.05, 0.86], WHITES[0]);
        }
        label::TOILET => {
            add([0.06, 0.2, 0.0], [w - 0.06, d, 0.4], WHITES[0]);
            add([0.0, 0.0, 0.35], [w, 0.2, 0.8], WHITES[0]);
        }
        label::BATHTUB => add([0.0, 0.0, 0.0], [w, d, 0.56], WHITES[0]),
        label::SHOWER_CURTAIN => add([0.0, 0.0, 0.1], [w, d, 1.95], pick(rng, FABRICS)),
        _ => {
            let h = rng.range(0.3, 1.2) as f32;
            add(
                [0.0, 0.0, 0.0],
                [w, d, h],
                if rng.below(2) == 0 { wood } else { fabric },
            );
        }
    }
    v
}

/// A rectangle `[lo, hi]` on the floor.
type Rect = ([f32; 2], [f32; 2]);

fn overlaps(a: &Rect, b: &Rect, margin: f32) -> bool {
    (0..2).all(|k| a.0[k] < b.1[k] + margin && b.0[k] < a.1[k] + margin)
}

fn inside(r: &Rect, p: [f32; 2], margin: f32) -> bool {
    (0..2).all(|k| p[k] >= r.0[k] + margin && p[k] <= r.1[k] - margin)
}

/// Places the furniture piece's local boxes at `origin` (its back-left corner before rotation)
/// turned by `quarter` quarter turns, returning world boxes.
fn place(parts: &[Boxy], w: f32, d: f32, origin: [f32; 2], quarter: usize) -> Vec<Boxy> {
    let map = |x: f32, y: f32| -> [f32; 2] {
        let (x, y) = match quarter % 4 {
            0 => (x, y),
            1 => (d - y, x),
            2 => (w - x, d - y),
            _ => (y, w - x),
        };
        [origin[0] + x, origin[1] + y]
    };
    parts
        .iter()
        .map(|b| {
            let a = map(b.lo[0], b.lo[1]);
            let c = map(b.hi[0], b.hi[1]);
            Boxy {
                lo: [a[0].min(c[0]), a[1].min(c[1]), b.lo[2]],
                hi: [a[0].max(c[0]), a[1].max(c[1]), b.hi[2]],
                ..*b
            }
        })
        .collect()
}

/// A thin patch on the inner face of one of the outer walls: wall 0 at y = 0 (facing +y),
/// 1 at x = W (facing -x), 2 at y = D (facing -y), 3 at x = 0 (facing +x).
fn wall_patch(
    wall: usize,
    size: [f32; 2],
    room: [f32; 2],
    along: f32,
    z: [f32; 2],
    depth: f32,
) -> ([f32; 3], [f32; 3]) {
    let [wd, dd] = room;
    let (a0, a1) = (along, along + size[0]);
    match wall {
        0 => ([a0, 0.0, z[0]], [a1, depth, z[1]]),
        1 => ([wd - depth, a0, z[0]], [wd, a1, z[1]]),
        2 => ([a0, dd - depth, z[0]], [a1, dd, z[1]]),
        _ => ([0.0, a0, z[0]], [depth, a1, z[1]]),
    }
}

/// Generates one room.
fn make_room(rng: &mut Rng) -> Room {
    let wd = rng.range(3.5, 8.0) as f32;
    let dd = rng.range(3.5, 8.0) as f32;
    let h = rng.range(2.4, 3.0) as f32;
    let wall = pick(rng, WALLS);
    let mut boxes = vec![
        bx(
            [-0.1, -0.1, -0.1],
            [wd + 0.1, dd + 0.1, 0.0],
            label::FLOOR,
            pick(rng, FLOORS),
        ),
        bx(
            [-0.1, -0.1, h],
            [wd + 0.1, dd + 0.1, h + 0.1],
            label::CEILING,
            pick(rng, CEILINGS),
        ),
        bx([-0.1, -0.1, 0.0], [wd + 0.1, 0.0, h], label::WALL, wall),
        bx([wd, -0.1, 0.0], [wd + 0.1, dd + 0.1, h], label::WALL, wall),
        bx([-0.1, dd, 0.0], [wd + 0.1, dd + 0.1, h], label::WALL, wall),
        bx([-0.1, -0.1, 0.0], [0.0, dd + 0.1, h], label::WALL, wall),
    ];
    let mut free: Vec<Rect> = vec![([0.0, 0.0], [wd, dd])];
    // L-shape: a solid block fills one corner (its faces are walls too).
    if wd > 4.5 && dd > 4.5 && rng.below(2) == 0 {
        let cw = rng.range(1.2, (wd * 0.45) as f64) as f32;
        let cd = rng.range(1.2, (dd * 0.45) as f64) as f32;
        boxes.push(bx([wd - cw, dd - cd, 0.0], [wd, dd, h], label::WALL, wall));
        free = vec![([0.0, 0.0], [wd, dd - cd]), ([0.0, dd - cd], [wd - cw, dd])];
    }
    let mut used: Vec<Rect> = Vec::new();
    let room_size = [wd, dd];
    let wall_len = |w: usize| if w.is_multiple_of(2) { wd } else { dd };
    // Openings and wall decorations; each keeps a stretch of its wall free.
    let mut wall_used: Vec<(usize, f32, f32)> = Vec::new();
    let mut wall_slot = |rng: &mut Rng, width: f32| -> Option<(usize, f32)> {
        for _ in 0..20 {
            let w = rng.below(4);
            let len = wall_len(w);
            // The L block covers the far ends of walls 1 and 2; stay in their first half.
            let usable = if free.len() > 1 && (w == 1 || w == 2) {
                len * 0.5
            } else {
                len
            };
            if usable < width + 0.4 {
                continue;
            }
            let a = rng.range(0.2, (usable - width - 0.2) as f64) as f32;
            if wall_used
                .iter()
                .all(|&(uw, s, e)| uw != w || a > e + 0.2 || a + width < s - 0.2)
            {
                wall_used.push((w, a, a + width));
                return Some((w, a));
            }
        }
        None
    };
    if let Some((w, a)) = wall_slot(rng, 0.9) {
        let (lo, hi) = wall_patch(w, [0.9, 0.0], room_size, a, [0.0, 2.05], 0.04);
        boxes.push(bx(lo, hi, label::DOOR, pick(rng, WOODS)));
        let (lo, hi) = wall_patch(w, [0.9, 0.0], room_size, a, [0.0, 0.0], 0.0);
        used.push(([lo[0] - 0.5, lo[1] - 0.5], [hi[0] + 0.5, hi[1] + 0.5]));
    }
    for _ in 0..1 + rng.below(3) {
        let ww = rng.range(0.8, 1.6) as f32;
        if let Some((w, a)) = wall_slot(rng, ww + 0.5) {
            let sill = rng.range(0.8, 1.0) as f32;
            let (lo, hi) = wall_patch(
                w,
                [ww, 0.0],
                room_size,
                a + 0.25,
                [sill, sill + rng.range(1.0, 1.3) as f32],
                0.03,
            );
            boxes.push(bx(lo, hi, label::WINDOW, pick(rng, GLASS)));
            if rng.below(2) == 0 {
                let fabric = pick(rng, FABRICS);
                for off in [0.0, ww + 0.25] {
                    let (lo, hi) =
                        wall_patch(w, [0.25, 0.0], room_size, a + off, [0.3, h - 0.15], 0.08);
                    boxes.push(bx(lo, hi, label::CURTAIN, fabric));
                }
            }
        }
    }
    for _ in 0..rng.below(4) {
        let pw = rng.range(0.35, 0.9) as f32;
        if let Some((w, a)) = wall_slot(rng, pw) {
            let z0 = rng.range(1.2, 1.6) as f32;
            let (lo, hi) = wall_patch(
                w,
                [pw, 0.0],
                room_size,
                a,
                [z0, z0 + rng.range(0.3, 0.7) as f32],
                0.025,
            );
            boxes.push(bx(lo, hi, label::PICTURE, pick(rng, ARTS)));
        }
    }
    // Furniture of the room's type.
    let kind = ROOM_TYPES[rng.below(ROOM_TYPES.len())];
    for &(class, most) in kind {
        for _ in 0..1 + rng.below(most) {
            place_furniture(rng, class, &free, &mut used, &mut boxes, room_size);
        }
    }
    Room {
        boxes,
        free,
        height: h,
    }
}

/// Tries a few spots for one piece of furniture; gives up quietly when the room is full.
fn place_furniture(
    rng: &mut Rng,
    class: i32,
    free: &[Rect],
    used: &mut Vec<Rect>,
    boxes: &mut Vec<Boxy>,
    room: [f32; 2],
) {
    let [w, d] = footprint(rng, class);
    let parts = furniture_parts(rng, class, w, d);
    for _ in 0..30 {
        let (origin, quarter) = if against_wall(class) {
            // Back to wall `k`: quarter turns that make the local +y point into the room.
            let k = rng.below(4);
            let along =
                |len: f32, rng: &mut Rng| rng.range(0.05, (len - w - 0.05).max(0.06) as f64) as f32;
            match k {
                0 => ([along(room[0], rng), 0.0], 0),
                1 => ([room[0] - d, along(room[1], rng)], 1),
                2 => ([along(room[0], rng), room[1] - d], 2),
                _ => ([0.0, along(room[1], rng)], 3),
            }
        } else {
            let q = rng.below(4);
            (
                [
                    rng.range(0.3, room[0] as f64 - 1.0) as f32,
                    rng.range(0.3, room[1] as f64 - 1.0) as f32,
                ],
                q,
            )
        };
        let (ew, ed) = if quarter % 2 == 0 { (w, d) } else { (d, w) };
        let rect: Rect = (origin, [origin[0] + ew, origin[1] + ed]);
        let fits = free
            .iter()
            .any(|f| inside(f, rect.0, -0.001) && inside(f, rect.1, -0.001));
        if fits && !used.iter().any(|u| overlaps(u, &rect, 0.1)) {
            used.push(rect);
            let object = used.len();
            boxes.extend(
                place(&parts, w, d, origin, quarter)
                    .into_iter()
                    .map(|b| Boxy { object, ..b }),
            );
            return;
        }
    }
}

/// Small moves of the free-standing furniture between scans of one room (chairs get pushed).
fn rescan_variation(room: &Room, rng: &mut Rng) -> Room {
    let mut r = room.clone();
    for b in &mut r.boxes {
        if matches!(b.label, label::CHAIR) {
            // The whole chair moves together: its parts share an offset drawn for the piece.
            let mut local = rng.fork(b.object as u64);
            let dx = local.range(-0.15, 0.15) as f32;
            let dy = local.range(-0.15, 0.15) as f32;
            b.lo[0] += dx;
            b.hi[0] += dx;
            b.lo[1] += dy;
            b.hi[1] += dy;
        }
    }
    r
}

// ---------------------------------------------------------------------------------------------
// The camera

/// A camera pose: position and camera-to-world rotation (columns: right, down, forward).
#[derive(Clone, Copy, Debug)]
struct Camera {
    pos: [f32; 3],
    rot: [[f32; 3]; 3],
}

impl Camera {
    fn looking(pos: [f32; 3], yaw: f32, pitch: f32) -> Self {
        let f = [
            pitch.cos() * yaw.cos(),
            pitch.cos() * yaw.sin(),
            pitch.sin(),
        ];
        let r = [yaw.sin(), -yaw.cos(), 0.0];
        // down = forward x right, so that right x down = forward (x right, y down, z forward).
        let dn = [
            f[1] * r[2] - f[2] * r[1],
            f[2] * r[0] - f[0] * r[2],
            f[0] * r[1] - f[1] * r[0],
        ];
        Camera {
            pos,
            rot: [0, 1, 2].map(|i| [r[i], dn[i], f[i]]),
        }
    }

    fn to_world_dir(self, v: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|i| self.rot[i][0] * v[0] + self.rot[i][1] * v[1] + self.rot[i][2] * v[2])
    }

    fn pose(&self) -> [[f64; 4]; 4] {
        let row = |i: usize| {
            let r = self.rot[i];
            [r[0] as f64, r[1] as f64, r[2] as f64, self.pos[i] as f64]
        };
        [row(0), row(1), row(2), [0.0, 0.0, 0.0, 1.0]]
    }
}

/// Nearest hit of a ray with the boxes: (distance, box index, face axis).
fn cast(o: [f32; 3], d: [f32; 3], boxes: &[&Boxy]) -> Option<(f32, usize, usize)> {
    let inv = d.map(|x| 1.0 / x);
    let mut best: Option<(f32, usize, usize)> = None;
    for (bi, b) in boxes.iter().enumerate() {
        let (mut tn, mut tf, mut axis) = (f32::NEG_INFINITY, f32::INFINITY, 0);
        for a in 0..3 {
            let t1 = (b.lo[a] - o[a]) * inv[a];
            let t2 = (b.hi[a] - o[a]) * inv[a];
            let (lo, hi) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
            if lo > tn {
                tn = lo;
                axis = a;
            }
            tf = tf.min(hi);
        }
        // A camera inside a box (tn < 0) sees out through it rather than its inside.
        if tn <= tf && tn > 0.05 && best.is_none_or(|(t, _, _)| tn < t) {
            best = Some((tn, bi, axis));
        }
    }
    best
}

fn shade(b: &Boxy, p: [f32; 3], axis: usize) -> [f32; 3] {
    let (u, v) = match axis {
        0 => (p[1], p[2]),
        1 => (p[0], p[2]),
        _ => (p[0], p[1]),
    };
    let tex = match b.material.pattern {
        Pattern::Plain => 0.0,
        Pattern::Stripes { period, amp } => {
            amp * (u / period * std::f32::consts::TAU + (v * 3.1).sin()).sin()
        }
        Pattern::Checker { period, amp } => {
            let c = ((u / period).floor() as i64 + (v / period).floor() as i64).rem_euclid(2);
            amp * (c as f32 * 2.0 - 1.0)
        }
        Pattern::Blotch { scale, amp } => {
            amp * ((u * scale).sin() * (v * scale * 1.3).cos()
                + (u * scale * 0.37 + v * scale * 0.61).sin())
                * 0.5
        }
    };
    // A fixed "light from above" so that the faces of one box differ in brightness.
    let light = [0.82, 0.74, 1.0][axis];
    b.material.base.map(|c| c * light * (1.0 + tex))
}

/// The boxes a camera can possibly see within the sensor range.
fn visible_boxes<'a>(room: &'a Room, cam: &Camera) -> Vec<&'a Boxy> {
    let f = [cam.rot[0][2], cam.rot[1][2], cam.rot[2][2]];
    room.boxes
        .iter()
        .filter(|b| {
            let corners =
                (0..8).map(|c| [0, 1, 2].map(|a| if c >> a & 1 == 0 { b.lo[a] } else { b.hi[a] }));
            let mut in_front = false;
            let mut near = false;
            for c in corners {
                let v = [c[0] - cam.pos[0], c[1] - cam.pos[1], c[2] - cam.pos[2]];
                in_front |= v[0] * f[0] + v[1] * f[1] + v[2] * f[2] > 0.0;
                near |= (0..3).map(|a| v[a] * v[a]).sum::<f32>() < MAX_DEPTH * MAX_DEPTH;
            }
            // A box can be near with no corner near (a wall); test the closest point too.
            let closest: f32 = (0..3)
                .map(|a| (cam.pos[a].clamp(b.lo[a], b.hi[a]) - cam.pos[a]).powi(2))
                .sum();
            in_front && (near || closest < MAX_DEPTH * MAX_DEPTH)
        })
        .collect()
}

/// Renders one frame: camera-frame points, colours and labels (before cropping).
fn render(room: &Room, cam: &Camera, exposure: f32, rng: &mut Rng) -> Cloud {
    let boxes = visible_boxes(room, cam);
    let focal = (IMAGE_W as f32 / 2.0) / (HFOV_DEG.to_radians() / 2.0).tan();
    // Missing parts: a few blobs of invalid depth, as real sensors give on dark or shiny surfaces.
    let blobs: Vec<(f32, f32, f32)> = (0..rng.below(4))
        .map(|_| {
            (
                rng.range(0.0, IMAGE_W as f64) as f32,
                rng.range(0.0, IMAGE_H as f64) as f32,
                rng.range(4.0, 14.0) as f32,
            )
        })
        .collect();
    let mut cloud = Cloud {
        colors: Some(Vec::new()),
        labels: Some(Vec::new()),
        ..Default::default()
    };
    for py in 0..IMAGE_H {
        for px in 0..IMAGE_W {
            let (u, v) = (px as f32 + 0.5, py as f32 + 0.5);
            if blobs
                .iter()
                .any(|&(bx, by, r)| (u - bx).powi(2) + (v - by).powi(2) < r * r)
                || rng.f32() < 0.03
            {
                continue;
            }
            let dc = [
                (u - IMAGE_W as f32 / 2.0) / focal,
                (v - IMAGE_H as f32 / 2.0) / focal,
                1.0,
            ];
            let n = (dc[0] * dc[0] + dc[1] * dc[1] + 1.0).sqrt();
            let dc = dc.map(|x| x / n);
            let dw = cam.to_world_dir(dc);
            let Some((t, bi, axis)) = cast(cam.pos, dw, &boxes) else {
                continue;
            };
            if t > MAX_DEPTH {
                continue;
            }
            // Grazing surfaces return unreliable depth: drop most of them.
            if dw[axis].abs() < 0.15 && rng.f32() < 0.7 {
                continue;
            }
            let hit = [0, 1, 2].map(|a| cam.pos[a] + dw[a] * t);
            let sigma = 0.0015 + 0.0019 * (t - 0.4).max(0.0).powi(2);
            let tn = t + sigma * rng.normal() as f32;
            cloud.points.push(dc.map(|x| x * tn));
            cloud
                .colors
                .as_mut()
                .unwrap()
                .push(shade(boxes[bi], hit, axis));
            cloud.labels.as_mut().unwrap().push(boxes[bi].label);
        }
    }
    let gain = camera_gain(cloud.colors.as_deref().unwrap_or(&[]), exposure, rng);
    for c in cloud.colors.as_mut().into_iter().flatten() {
        for a in 0..3 {
            c[a] = (c[a] * gain[a] + 0.015 * rng.normal() as f32).clamp(0.0, 1.0);
        }
    }
    cloud
}

/// Mean luminance auto exposure drives every frame towards.
const AE_TARGET: f32 = 0.45;
/// How far auto exposure corrects a frame's brightness (1: fully, 0: not at all).
const AE_STRENGTH: f32 = 0.8;

/// The per-channel gain of one frame, as an RGB-D camera's auto exposure and auto white balance
/// set it: the frame's brightness pulled towards a target (a frame facing a dark sofa comes out
/// brighter than one facing a white wall, so one surface's colour changes from frame to frame),
/// the scan's exposure, and a small white-balance drift per frame.
fn camera_gain(colors: &[[f32; 3]], exposure: f32, rng: &mut Rng) -> [f32; 3] {
    let n = colors.len().max(1) as f32;
    let luma = colors
        .iter()
        .map(|c| 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2])
        .sum::<f32>()
        / n;
    let auto = (AE_TARGET / luma.max(0.05))
        .powf(AE_STRENGTH)
        .clamp(0.6, 1.8);
    let balance = [0, 1, 2].map(|_| 1.0 + 0.04 * rng.normal() as f32);
    balance.map(|b| b * auto * exposure)
}

/// Crop to the 2 m sphere around the centroid, then the 0.04 m grid (what ScanNetPR stores).
fn make_keyframe(raw: &Cloud) -> Cloud {
    let n = raw.len().max(1) as f64;
    let mut c = [0f64; 3];
    for p in &raw.points {
        for a in 0..3 {
            c[a] += p[a] as f64 / n;
        }
    }
    let keep: Vec<usize> = (0..raw.len())
        .filter(|&i| {
            (0..3)
                .map(|a| (raw.points[i][a] as f64 - c[a]).powi(2))
                .sum::<f64>()
                < (CROP_RADIUS as f64).powi(2)
        })
        .collect();
    let cropped = raw.select(&keep);
    let s = grid_subsample(
        &cropped.points,
        cropped.colors.as_deref(),
        cropped.labels.as_deref(),
        KEYFRAME_GRID,
    );
    Cloud {
        points: s.points,
        colors: s.colors,
        labels: s.labels,
    }
}

/// A walk through the free floor: waypoints joined by straight segments, sampled every STEP.
fn trajectory(room: &Room, rng: &mut Rng, length: f32) -> Vec<[f32; 2]> {
    let tall: Vec<Rect> = room
        .boxes
        .iter()
        .filter(|b| {
            b.hi[2] > 0.9
                && b.lo[2] < 1.9
                && !matches!(b.label, label::WALL | label::CEILING | label::FLOOR)
        })
        .map(|b| ([b.lo[0], b.lo[1]], [b.hi[0], b.hi[1]]))
        .collect();
    let ok = |p: [f32; 2]| {
        room.free.iter().any(|f| inside(f, p, 0.5))
            && !tall.iter().any(|t| {
                inside(
                    &([t.0[0] - 0.3, t.0[1] - 0.3], [t.1[0] + 0.3, t.1[1] + 0.3]),
                    p,
                    0.0,
                )
            })
    };
    let random_point = |rng: &mut Rng| -> Option<[f32; 2]> {
        for _ in 0..50 {
            let f = room.free[rng.below(room.free.len())];
            let p = [
                rng.range(f.0[0] as f64, f.1[0] as f64) as f32,
                rng.range(f.0[1] as f64, f.1[1] as f64) as f32,
            ];
            if ok(p) {
                return Some(p);
            }
        }
        None
    };
    let mut path = Vec::new();
    let Some(mut cur) = random_point(rng) else {
        return path;
    };
    path.push(cur);
    let mut walked = 0.0;
    let mut tries = 0;
    while walked < length && tries < 200 {
        tries += 1;
        let Some(next) = random_point(rng) else { break };
        let len = ((next[0] - cur[0]).powi(2) + (next[1] - cur[1]).powi(2)).sqrt();
        let steps = (len / STEP).ceil() as usize;
        let seg: Vec<[f32; 2]> = (1..=steps)
            .map(|s| {
                let t = s as f32 / steps as f32;
                [
                    cur[0] + (next[0] - cur[0]) * t,
                    cur[1] + (next[1] - cur[1]) * t,
                ]
            })
            .collect();
        if len < 1.0 || !seg.iter().all(|&p| ok(p)) {
            continue;
        }
        path.extend(seg);
        walked += len;
        cur = next;
    }
    path
}

/// One written keyframe.
struct Written {
    points: usize,
}

/// Scans `room` once and writes its keyframes under `dir` (the scene folder).
fn scan_room(
    room: &Room,
    scene: &str,
    dir: &Path,
    cfg: &SynthConfig,
    rng: &mut Rng,
) -> Result<Vec<Written>> {
    for sub in ["input_pcd", "input_pcd_0mean", "pose"] {
        let p = dir.join(sub);
        std::fs::create_dir_all(&p).map_err(|e| Error::io(&p, e))?;
    }
    let exposure = rng.range(0.88, 1.12) as f32;
    let path = trajectory(room, rng, cfg.keyframes_per_scan as f32 * 1.6);
    let (phase, swing, speed) = (
        rng.range(0.0, std::f64::consts::TAU) as f32,
        rng.range(0.6, 1.2) as f32,
        rng.range(0.15, 0.35) as f32,
    );
    let mut last: Option<([f64; 3], [f32; 3])> = None;
    let mut out = Vec::new();
    for (k, w) in path.iter().enumerate() {
        if out.len() >= cfg.keyframes_per_scan {
            break;
        }
        let heading = if k + 1 < path.len() {
            (path[k + 1][1] - w[1]).atan2(path[k + 1][0] - w[0])
        } else {
            0.0
        };
        // Look around while walking: heading plus a slow sway, pitched down like a hand-held scan.
        let yaw = heading + swing * (phase + k as f32 * speed).sin();
        let pitch = -(0.25 + 0.15 * (phase * 1.7 + k as f32 * 0.11).sin());
        let height = (1.45 + 0.15 * (phase + k as f32 * 0.07).cos()).min(room.height - 0.4);
        let cam = Camera::looking([w[0], w[1], height], yaw, pitch);
        let kf = make_keyframe(&render(room, &cam, exposure, rng));
        if kf.len() < MIN_POINTS {
            continue;
        }
        let pose = cam.pose();
        let centroid =
            crate::data::scannetpr::world_centroid(&kf.points, &pose).expect("non-empty keyframe");
        let moved = match last {
            None => true,
            Some((c, p)) => {
                let dc = (0..3)
                    .map(|a| (c[a] - centroid[a]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let dp = (0..3)
                    .map(|a| ((p[a] - cam.pos[a]) as f64).powi(2))
                    .sum::<f64>()
                    .sqrt();
                dc > KEYFRAME_MOTION || dp > KEYFRAME_MOTION
            }
        };
        if !moved {
            continue;
        }
        last = Some((centroid, cam.pos));
        let fid = k * 15;
        write_keyframe(dir, scene, fid, &kf, &pose)?;
        out.push(Written { points: kf.len() });
    }
    Ok(out)
}

fn write_keyframe(
    dir: &Path,
    scene: &str,
    fid: usize,
    kf: &Cloud,
    pose: &[[f64; 4]; 4],
) -> Result<()> {
    let name = format!("{scene}_{fid}_sub.ply");
    write_ply(&dir.join("input_pcd").join(&name), kf)?;
    let n = kf.len() as f64;
    let mut mean = [0f64; 3];
    for p in &kf.points {
        for a in 0..3 {
            mean[a] += p[a] as f64 / n;
        }
    }
    let meaned = Cloud {
        points: kf
            .points
            .iter()
            .map(|p| [0, 1, 2].map(|a| (p[a] as f64 - mean[a]) as f32))
            .collect(),
        ..kf.clone()
    };
    write_ply(&dir.join("input_pcd_0mean").join(&name), &meaned)?;
    write_pose(&dir.join("pose").join(format!("{fid}.txt")), pose)
}

/// Builds room `r` (the same for all its scans), varies it for scan `k`, and scans it.
fn run_job(out: &Path, cfg: &SynthConfig, root: &Rng, r: usize, k: usize) -> Result<Vec<Written>> {
    let room = make_room(&mut root.fork(r as u64));
    let mut rng = root.fork(((r as u64) << 8 | k as u64) + (1 << 40));
    let room = if k == 0 {
        room
    } else {
        rescan_variation(&room, &mut rng)
    };
    let scene = format!("scene{r:04}_{k:02}");
    scan_room(
        &room,
        &scene,
        &out.join("scans").join(&scene),
        cfg,
        &mut rng,
    )
}

/// A finished scan: its job index and what it wrote.
type JobOutput = (usize, Vec<Written>);

/// `rooms / parts`, rounded to the nearest, at least one: the default val and test rooms
/// (`parts` 5 here; the demo takes other shares).
pub fn rooms_share(rooms: usize, parts: usize) -> usize {
    ((rooms + parts / 2) / parts.max(1)).max(1)
}

/// Which split each room goes to (train, val, test), shuffled by the seed: `val` and `test`
/// rooms (checked by [`generate_with_progress`] to leave a train room) from 3 rooms on.
fn assign_splits(rooms: usize, val: usize, test: usize, rng: &mut Rng) -> Vec<Vec<Split>> {
    if rooms < 3 {
        return (0..rooms)
            .map(|r| {
                if r + 1 == rooms {
                    vec![Split::Train, Split::Val, Split::Test]
                } else {
                    vec![Split::Train]
                }
            })
            .collect();
    }
    let (n_val, n_test) = (val, test);
    let mut order: Vec<usize> = (0..rooms).collect();
    rng.shuffle(&mut order);
    let mut out = vec![Vec::new(); rooms];
    for (k, &r) in order.iter().enumerate() {
        out[r].push(if k < n_test {
            Split::Test
        } else if k < n_test + n_val {
            Split::Val
        } else {
            Split::Train
        });
    }
    out
}

/// Generates a synthetic ScanNetPR under `out` (created if needed).
pub fn generate(out: &Path, cfg: &SynthConfig) -> Result<SynthSummary> {
    generate_with_progress(out, cfg, &|_, _| {})
}

/// [`generate`], calling `progress(scans done, scans in all)` after each scan (from any thread).
pub fn generate_with_progress(
    out: &Path,
    cfg: &SynthConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<SynthSummary> {
    if cfg.rooms == 0 || cfg.scans_per_room == 0 || cfg.keyframes_per_scan == 0 {
        return Err(Error::Invalid(
            "synth: rooms, scans per room and keyframes per scan must be at least 1".into(),
        ));
    }
    if cfg.rooms > 10_000 || cfg.scans_per_room > 100 {
        return Err(Error::Invalid(
            "synth: at most 10000 rooms and 100 scans per room (scene names are sceneXXXX_YY)"
                .into(),
        ));
    }
    let val = cfg.val_rooms.unwrap_or(rooms_share(cfg.rooms, 5));
    let test = cfg.test_rooms.unwrap_or(rooms_share(cfg.rooms, 5));
    // Tiny sets of default sizes put their last room in every split (assign_splits).
    let asked = cfg.val_rooms.is_some() || cfg.test_rooms.is_some();
    if asked && (val == 0 || test == 0) {
        return Err(Error::Invalid(format!(
            "synth: every split needs a room, so --val-rooms and --test-rooms must be at least 1 \
             (asked: {val} val, {test} test)"
        )));
    }
    if asked && val + test >= cfg.rooms {
        return Err(Error::Invalid(format!(
            "synth: {} rooms cannot hold {} val rooms, {} test rooms and a train room apart \
             (without --val-rooms and --test-rooms, fewer than 3 rooms put the last room in \
             every split)",
            cfg.rooms, val, test
        )));
    }
    let scans = out.join("scans");
    let holds_scenes = std::fs::read_dir(&scans).is_ok_and(|mut e| e.next().is_some());
    if holds_scenes && cfg.replace {
        std::fs::remove_dir_all(&scans).map_err(|e| Error::io(&scans, e))?;
        // Neighbour limits measured on the scenes just removed would pass for this data's.
        let calibration = out.join(crate::pyramid::CALIBRATION_FILE);
        if calibration.exists() {
            std::fs::remove_file(&calibration).map_err(|e| Error::io(&calibration, e))?;
        }
    } else if holds_scenes {
        // A scene is a folder; files alone (a README) are not scenes, but they are kept.
        let scenes = std::fs::read_dir(&scans)
            .is_ok_and(|mut e| e.any(|e| e.is_ok_and(|e| e.path().is_dir())));
        let what = if scenes {
            "already holds scenes"
        } else {
            "is not empty (it holds files)"
        };
        return Err(Error::dataset(
            &scans,
            format!(
                "{what}: synth writes a data set into an empty folder (pass --replace to \
                 remove them first, or choose another --out)"
            ),
        ));
    }
    if out.exists() && !out.is_dir() {
        return Err(Error::dataset(
            out,
            "is a file, not a folder for the data set",
        ));
    }
    // The split lists' folder first: a place it cannot be made fails before any scene is
    // written.
    let views = out.join("views/Tasks/Benchmark");
    std::fs::create_dir_all(&views).map_err(|e| Error::io(&views, e))?;
    let written = write_scenes(out, cfg, (val, test), &views, progress);
    if written.is_err() {
        // Half a data set would only block the next run ("already holds scenes"): the scenes
        // folder was empty or absent when this run began, so it goes.
        let _ = std::fs::remove_dir_all(&scans);
    }
    written
}

/// The scenes and split lists of [`generate`] (into an `out` whose `scans/` holds no scene).
fn write_scenes(
    out: &Path,
    cfg: &SynthConfig,
    (val, test): (usize, usize),
    views: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<SynthSummary> {
    let root_rng = Rng::new(cfg.seed);
    let splits = assign_splits(cfg.rooms, val, test, &mut root_rng.fork(u64::MAX));
    // Jobs: (room, scan, splits the scan is listed in).
    let mut jobs: Vec<(usize, usize, Vec<Split>)> = Vec::new();
    for (r, s) in splits.iter().enumerate() {
        let scans = if s.contains(&Split::Train) {
            cfg.scans_per_room
        } else {
            1
        };
        for k in 0..scans {
            // The test list names one scan per room (a room in every split only happens in tiny sets).
            let listed: Vec<Split> = s
                .iter()
                .copied()
                .filter(|&sp| sp != Split::Test || k == 0)
                .collect();
            jobs.push((r, k, listed));
        }
    }
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(jobs.len())
        .max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<Result<Vec<JobOutput>>> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                sc.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let j = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some((r, k, _)) = jobs.get(j) else { break };
                        mine.push((j, run_job(out, cfg, &root_rng, *r, *k)?));
                        let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                        progress(d, jobs.len());
                    }
                    Ok(mine)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("synth worker panicked"))
            .collect()
    });
    let mut per_job: Vec<Vec<Written>> = (0..jobs.len()).map(|_| Vec::new()).collect();
    for r in results {
        for (j, w) in r? {
            per_job[j] = w;
        }
    }
    let mut summary = SynthSummary::default();
    let (mut total_pts, mut total_kf) = (0usize, 0usize);
    for ((r, k, listed), written) in jobs.iter().zip(&per_job) {
        let scene = format!("scene{r:04}_{k:02}");
        for sp in listed {
            let i = Split::ALL.iter().position(|s| s == sp).unwrap();
            summary.scenes[i].push(scene.clone());
            summary.keyframes[i] += written.len();
        }
        total_kf += written.len();
        total_pts += written.iter().map(|w| w.points).sum::<usize>();
    }
    summary.mean_points = total_pts as f64 / total_kf.max(1) as f64;
    for (i, sp) in Split::ALL.iter().enumerate() {
        let text: String = summary.scenes[i].iter().map(|s| format!("{s}\n")).collect();
        write_atomic(
            &views.join(format!("scannetv2_{}.txt", sp.name())),
            text.as_bytes(),
        )?;
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_exposure_brightens_dark_frames_and_dims_bright_ones() {
        let mut rng = Rng::new(3);
        let dark = camera_gain(&[[0.1; 3]; 50], 1.0, &mut rng);
        let bright = camera_gain(&[[0.9; 3]; 50], 1.0, &mut rng);
        let neutral = camera_gain(&[[AE_TARGET; 3]; 50], 1.1, &mut rng);
        assert!(dark.iter().all(|&g| g > 1.4), "{dark:?}");
        assert!(bright.iter().all(|&g| g < 0.75), "{bright:?}");
        // At the target only the scan's exposure and the white balance remain.
        assert!(
            neutral.iter().all(|&g| (g - 1.1).abs() < 0.2),
            "{neutral:?}"
        );
        // White balance differs per channel.
        assert!(dark[0] != dark[1] || dark[1] != dark[2]);
    }
}

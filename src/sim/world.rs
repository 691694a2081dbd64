//! Scene description: the table, object shapes and kinds, the suction effector, and the
//! geometric queries (footprints, support heights) that the kinematics and scoring share.

use std::f32::consts::PI;

/// Table side in metres; the camera sees exactly the table.
pub const TABLE: f32 = 0.5;

/// CLIPort's block colours (`cliport/utils/utils.py` COLORS), kept by name so instructions and
/// splits can refer to them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Color {
    Blue,
    Red,
    Green,
    Orange,
    Yellow,
    Purple,
    Pink,
    Cyan,
    Brown,
    Gray,
    White,
}

/// CLIPort `TRAIN_COLORS` (used by seen-colour tasks, and by unseen-colour tasks in train mode).
pub const TRAIN_COLORS: [Color; 7] = [
    Color::Blue,
    Color::Red,
    Color::Green,
    Color::Yellow,
    Color::Brown,
    Color::Gray,
    Color::Cyan,
];
/// CLIPort `EVAL_COLORS` (unseen-colour tasks in test mode).
pub const EVAL_COLORS: [Color; 7] = [
    Color::Blue,
    Color::Red,
    Color::Green,
    Color::Orange,
    Color::Purple,
    Color::Pink,
    Color::White,
];

impl Color {
    pub const ALL: [Color; 11] = [
        Color::Blue,
        Color::Red,
        Color::Green,
        Color::Orange,
        Color::Yellow,
        Color::Purple,
        Color::Pink,
        Color::Cyan,
        Color::Brown,
        Color::Gray,
        Color::White,
    ];

    /// The colour an object was given (objects keep only their RGB).
    pub fn of_rgb(rgb: [u8; 3]) -> Option<Color> {
        Color::ALL.into_iter().find(|c| c.rgb() == rgb)
    }

    pub fn name(self) -> &'static str {
        match self {
            Color::Blue => "blue",
            Color::Red => "red",
            Color::Green => "green",
            Color::Orange => "orange",
            Color::Yellow => "yellow",
            Color::Purple => "purple",
            Color::Pink => "pink",
            Color::Cyan => "cyan",
            Color::Brown => "brown",
            Color::Gray => "gray",
            Color::White => "white",
        }
    }

    /// CLIPort's RGB values; gray and white are kept apart from the grey arm by brightness.
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Color::Blue => [78, 121, 167],
            Color::Red => [255, 87, 89],
            Color::Green => [89, 169, 79],
            Color::Orange => [242, 142, 43],
            Color::Yellow => [237, 201, 72],
            Color::Purple => [176, 122, 161],
            Color::Pink => [255, 157, 167],
            Color::Cyan => [118, 183, 178],
            Color::Brown => [156, 117, 95],
            Color::Gray => [186, 176, 172],
            Color::White => [255, 255, 255],
        }
    }
}

/// Flat object shapes for packing and kits (stand-ins for CLIPort's Google objects and kit
/// shapes). The first six are the seen set, the last six the unseen set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Piece {
    Star,
    Heart,
    Cross,
    Triangle,
    Hexagon,
    LetterL,
    Diamond,
    Arrow,
    LetterT,
    Crescent,
    LetterU,
    Pentagon,
}

pub const SEEN_PIECES: [Piece; 6] = [
    Piece::Star,
    Piece::Heart,
    Piece::Cross,
    Piece::Triangle,
    Piece::Hexagon,
    Piece::LetterL,
];
pub const UNSEEN_PIECES: [Piece; 6] = [
    Piece::Diamond,
    Piece::Arrow,
    Piece::LetterT,
    Piece::Crescent,
    Piece::LetterU,
    Piece::Pentagon,
];

impl Piece {
    pub fn name(self) -> &'static str {
        match self {
            Piece::Star => "star",
            Piece::Heart => "heart",
            Piece::Cross => "cross",
            Piece::Triangle => "triangle",
            Piece::Hexagon => "hexagon",
            Piece::LetterL => "letter L",
            Piece::Diamond => "diamond",
            Piece::Arrow => "arrow",
            Piece::LetterT => "letter T",
            Piece::Crescent => "crescent",
            Piece::LetterU => "letter U",
            Piece::Pentagon => "pentagon",
        }
    }

    /// Packing objects have a fixed colour per shape, as a real object has its own look; this
    /// also keeps shapes apart at 64x64 where a 5 cm object is only ~6 pixels wide.
    pub fn own_color(self) -> Color {
        match self {
            Piece::Star | Piece::Diamond => Color::Yellow,
            Piece::Heart | Piece::Arrow => Color::Red,
            Piece::Cross | Piece::LetterT => Color::Blue,
            Piece::Triangle | Piece::Crescent => Color::Orange,
            Piece::Hexagon | Piece::LetterU => Color::Purple,
            Piece::LetterL | Piece::Pentagon => Color::Green,
        }
    }

    /// Rotational symmetry order (how many yaws map the shape onto itself).
    pub fn symmetry(self) -> u32 {
        match self {
            Piece::Star | Piece::Pentagon => 5,
            Piece::Cross => 4,
            Piece::Triangle => 3,
            Piece::Hexagon => 6,
            Piece::Diamond => 2,
            _ => 1,
        }
    }

    /// A point well inside the shape (unit coordinates) where the suction cup grasps it; the
    /// centre is not inside for every shape (L, U, crescent).
    pub fn grasp_point(self) -> [f32; 2] {
        match self {
            Piece::LetterL => [-0.6, 0.2],
            Piece::LetterU => [0.0, 0.72],
            Piece::Crescent => [-0.7, 0.0],
            Piece::LetterT => [0.0, -0.2],
            Piece::Arrow => [-0.2, 0.0],
            Piece::Heart => [0.0, 0.1],
            _ => [0.0, 0.0],
        }
    }

    /// Inside test in unit coordinates (the shape fits the unit disc).
    pub fn contains(self, x: f32, y: f32) -> bool {
        match self {
            Piece::Star => in_star(x, y),
            Piece::Heart => {
                // Classic implicit heart, flipped so the point faces +y (down in the image).
                let (hx, hy) = (x * 1.15, -(y * 1.15) + 0.25);
                let a = hx * hx + hy * hy - 1.0;
                a * a * a - hx * hx * hy * hy * hy <= 0.0
            }
            Piece::Cross => {
                (x.abs() < 0.33 && y.abs() < 0.95) || (y.abs() < 0.33 && x.abs() < 0.95)
            }
            Piece::Triangle => in_regular(x, y, 3, 0.95),
            Piece::Hexagon => in_regular(x, y, 6, 0.95),
            Piece::Pentagon => in_regular(x, y, 5, 0.95),
            Piece::LetterL => {
                ((-0.9..=-0.3).contains(&x) && y.abs() <= 0.9)
                    || ((0.35..=0.9).contains(&y) && x.abs() <= 0.9)
            }
            Piece::Diamond => x.abs() / 0.6 + y.abs() / 0.95 <= 1.0,
            Piece::Arrow => {
                (y.abs() < 0.28 && (-0.95..=0.1).contains(&x))
                    || ((0.1..=0.95).contains(&x) && y.abs() <= (0.95 - x) * 0.85)
            }
            Piece::LetterT => {
                ((-0.9..=-0.4).contains(&y) && x.abs() <= 0.9) || (x.abs() <= 0.3 && y.abs() <= 0.9)
            }
            Piece::Crescent => x * x + y * y <= 0.9 && (x - 0.45) * (x - 0.45) + y * y > 0.45,
            Piece::LetterU => {
                ((0.4..=0.9).contains(&x.abs()) && y.abs() <= 0.9)
                    || ((0.45..=0.9).contains(&y) && x.abs() <= 0.9)
            }
        }
    }
}

fn in_regular(x: f32, y: f32, n: u32, r: f32) -> bool {
    // Intersection of n half-planes; apothem = r cos(pi/n); one vertex points to -y.
    let apothem = r * (PI / n as f32).cos();
    (0..n).all(|k| {
        let a = PI / 2.0 + (2.0 * k as f32 + 1.0) * PI / n as f32;
        x * a.cos() + y * a.sin() <= apothem
    })
}

fn in_star(x: f32, y: f32) -> bool {
    // A 5-pointed star as the union of a pentagon core and five triangular tips, tested in
    // polar form: radius limit interpolates linearly between tip (1.0) and notch (0.45).
    let r = (x * x + y * y).sqrt();
    if r > 0.95 {
        return false;
    }
    let seg = 2.0 * PI / 5.0;
    let a = (y.atan2(x) + PI / 2.0).rem_euclid(seg);
    let t = (a / (seg / 2.0) - 1.0).abs(); // 1 at tip, 0 at notch
    r <= 0.42 + (0.95 - 0.42) * t * t
}

/// Footprint shape in the object's local frame (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Rect {
        hx: f32,
        hy: f32,
    },
    Disc {
        r: f32,
    },
    /// Annulus (Hanoi disks): outer and inner radius.
    Ring {
        r: f32,
        inner: f32,
    },
    Piece {
        piece: Piece,
        scale: f32,
    },
}

impl Shape {
    pub fn contains(&self, lx: f32, ly: f32) -> bool {
        match *self {
            Shape::Rect { hx, hy } => lx.abs() <= hx && ly.abs() <= hy,
            Shape::Disc { r } => lx * lx + ly * ly <= r * r,
            Shape::Ring { r, inner } => {
                let d = lx * lx + ly * ly;
                d <= r * r && d >= inner * inner
            }
            Shape::Piece { piece, scale } => piece.contains(lx / scale, ly / scale),
        }
    }

    /// Radius of a disc around the origin that holds the whole shape.
    pub fn bound(&self) -> f32 {
        match *self {
            Shape::Rect { hx, hy } => (hx * hx + hy * hy).sqrt(),
            Shape::Disc { r } | Shape::Ring { r, .. } => r,
            Shape::Piece { scale, .. } => scale,
        }
    }

    pub fn grasp_point(&self) -> [f32; 2] {
        match *self {
            Shape::Ring { r, inner } => [(r + inner) / 2.0, 0.0],
            Shape::Piece { piece, scale } => {
                let g = piece.grasp_point();
                [g[0] * scale, g[1] * scale]
            }
            _ => [0.0, 0.0],
        }
    }

    /// Yaw symmetry order; 0 means any yaw matches (discs).
    pub fn symmetry(&self) -> u32 {
        match *self {
            Shape::Rect { hx, hy } if (hx - hy).abs() < 1e-4 => 4,
            Shape::Rect { .. } => 2,
            Shape::Disc { .. } | Shape::Ring { .. } => 0,
            Shape::Piece { piece, .. } => piece.symmetry(),
        }
    }

    /// Sample points of the footprint (local frame), used for support and containment. A fixed
    /// grid keeps both deterministic.
    pub fn samples(&self) -> Vec<[f32; 2]> {
        const N: usize = 9;
        let b = match *self {
            Shape::Rect { hx, hy } => [hx, hy],
            _ => [self.bound(), self.bound()],
        };
        let mut out = Vec::with_capacity(N * N);
        for j in 0..N {
            for i in 0..N {
                let x = b[0] * (2.0 * i as f32 / (N - 1) as f32 - 1.0) * 0.999;
                let y = b[1] * (2.0 * j as f32 / (N - 1) as f32 - 1.0) * 0.999;
                if self.contains(x, y) {
                    out.push([x, y]);
                }
            }
        }
        out
    }
}

/// How an object behaves for support and drawing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Blocks, packing objects, kit pieces, Hanoi disks: solid, graspable, support on top.
    Solid,
    /// A bowl: what lands inside its inner disc rests on its floor.
    Bowl,
    /// An open box: what lands inside its walls rests on its floor.
    Container,
    /// Thin slab on the table (zones, stands, kit boards): supports what is put on it.
    Slab,
    /// Painted marks (pegs, L corner, kit holes, zone shading): no height, no support.
    Mark,
}

/// Wall thickness of boxes and relative inner radius of bowls.
pub const WALL: f32 = 0.008;
pub const BOWL_INNER: f32 = 0.8;
pub const FLOOR: f32 = 0.004;

#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// Object id in the id map (1..=254; 0 is the table, 255 the arm).
    pub id: u8,
    pub kind: Kind,
    pub shape: Shape,
    pub rgb: [u8; 3],
    /// Centre x, y and bottom z in metres.
    pub pos: [f32; 3],
    pub yaw: f32,
    pub height: f32,
}

impl Object {
    pub fn top(&self) -> f32 {
        self.pos[2] + self.height
    }

    /// World point to local footprint coordinates.
    pub fn to_local(&self, x: f32, y: f32) -> [f32; 2] {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (x - self.pos[0], y - self.pos[1]);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    pub fn to_world(&self, l: [f32; 2]) -> [f32; 2] {
        let (s, c) = self.yaw.sin_cos();
        [
            self.pos[0] + c * l[0] - s * l[1],
            self.pos[1] + s * l[0] + c * l[1],
        ]
    }

    pub fn covers(&self, x: f32, y: f32) -> bool {
        let l = self.to_local(x, y);
        self.shape.contains(l[0], l[1])
    }

    /// The part of the footprint that counts as "inside" (bowl inner disc, box inner rect).
    pub fn inside(&self, x: f32, y: f32) -> bool {
        let l = self.to_local(x, y);
        match (self.kind, self.shape) {
            (Kind::Bowl, Shape::Disc { r }) => {
                l[0] * l[0] + l[1] * l[1] <= (r * BOWL_INNER).powi(2)
            }
            (Kind::Container, Shape::Rect { hx, hy }) => {
                l[0].abs() <= hx - WALL && l[1].abs() <= hy - WALL
            }
            _ => self.shape.contains(l[0], l[1]),
        }
    }

    /// Height at which something resting on this object at (x, y) sits, if it is under (x, y).
    pub fn support_at(&self, x: f32, y: f32) -> Option<f32> {
        if !self.covers(x, y) {
            return None;
        }
        match self.kind {
            Kind::Mark => None,
            Kind::Bowl | Kind::Container if self.inside(x, y) => Some(self.pos[2] + FLOOR),
            _ => Some(self.top()),
        }
    }

    /// CLIPort's zone-metric points (`get_box_object_points`, `get_mesh_object_points`): a
    /// grid at 2 cm pitch over the object's bounding box, each axis `np.arange(-d/2, d/2,
    /// 0.02)`, in world coordinates (z from the object's bottom).
    pub fn zone_points(&self) -> Vec<[f32; 3]> {
        let (hx, hy) = match self.shape {
            Shape::Rect { hx, hy } => (hx, hy),
            s => (s.bound(), s.bound()),
        };
        let (xs, ys, zs) = (
            arange_half(hx),
            arange_half(hy),
            arange_half(self.height / 2.0),
        );
        let mut out = Vec::with_capacity(xs.len() * ys.len() * zs.len());
        for &lz in &zs {
            for &ly in &ys {
                for &lx in &xs {
                    let w = self.to_world([lx, ly]);
                    out.push([w[0], w[1], self.pos[2] + self.height / 2.0 + lz]);
                }
            }
        }
        out
    }

    /// World positions of the footprint samples.
    pub fn world_samples(&self) -> Vec<[f32; 2]> {
        self.shape
            .samples()
            .into_iter()
            .map(|l| self.to_world(l))
            .collect()
    }
}

/// The suction effector: tool-tip position, yaw, suction state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Effector {
    pub pos: [f32; 3],
    pub yaw: f32,
    pub suction: bool,
}

/// Retracted pose: over the near edge of the table, where the arm enters the image.
pub const HOME: [f32; 3] = [0.25, 0.45, 0.2];
/// Tool pose `[x, y, z, roll, pitch, yaw]` at HOME with yaw 0: where every scene starts and
/// every demonstrated pick-and-place begins and ends.
pub const HOME_POSE: [f32; 6] = [HOME[0], HOME[1], HOME[2], 0.0, 0.0, 0.0];

impl Effector {
    /// `[x, y, z, roll, pitch, yaw]`; the suction cup points straight down (roll = pitch = 0).
    pub fn pose(&self) -> [f32; 6] {
        [self.pos[0], self.pos[1], self.pos[2], 0.0, 0.0, self.yaw]
    }
}
/// Where the arm's link enters the picture (below the bottom image border).
pub const ARM_BASE: [f32; 2] = [0.25, 0.56];

/// What the suction cup holds: object index, its offset from the tool tip in world axes at grasp
/// time, and the yaws at grasp time (held objects rotate with the effector).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Held {
    pub index: usize,
    pub offset: [f32; 2],
    pub dz: f32,
    pub eff_yaw: f32,
    pub obj_yaw: f32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct World {
    pub objects: Vec<Object>,
    pub effector: Effector,
    pub held: Option<Held>,
}

impl World {
    pub fn new(objects: Vec<Object>) -> Self {
        World {
            objects,
            effector: Effector {
                pos: HOME,
                yaw: 0.0,
                suction: false,
            },
            held: None,
        }
    }

    pub fn index_of(&self, id: u8) -> Option<usize> {
        self.objects.iter().position(|o| o.id == id)
    }

    /// Resting bottom height for object `index` if dropped at its current x, y, yaw: the highest
    /// support under any footprint sample, ignoring the object itself.
    pub fn rest_z(&self, index: usize) -> f32 {
        let obj = &self.objects[index];
        let mut z = 0.0f32;
        for p in obj.world_samples() {
            for (k, other) in self.objects.iter().enumerate() {
                if k == index {
                    continue;
                }
                if let Some(s) = other.support_at(p[0], p[1]) {
                    z = z.max(s);
                }
            }
        }
        z
    }

    /// Rest height for `index` as if it were moved to pose (x, y, yaw).
    pub fn rest_z_at(&self, index: usize, x: f32, y: f32, yaw: f32) -> f32 {
        let mut probe = self.clone();
        let o = &mut probe.objects[index];
        o.pos[0] = x;
        o.pos[1] = y;
        o.yaw = yaw;
        probe.rest_z(index)
    }
}

/// `np.arange(-half, half, ZONE_PITCH)`, computed in f64 as numpy does; a zero extent
/// (a flat mark) gives the one point 0.
fn arange_half(half: f32) -> Vec<f32> {
    let (start, stop, step) = (
        -f64::from(half),
        f64::from(half),
        f64::from(super::rules::ZONE_PITCH),
    );
    let n = ((stop - start) / step).ceil().max(1.0) as usize;
    (0..n).map(|k| (start + k as f64 * step) as f32).collect()
}

/// Smallest signed angle equivalent to `a` under `sym`-fold symmetry (0 = any yaw matches).
pub fn wrap_sym(a: f32, sym: u32) -> f32 {
    if sym == 0 {
        return 0.0;
    }
    let period = 2.0 * PI / sym as f32;
    let r = a.rem_euclid(period);
    if r > period / 2.0 {
        r - period
    } else {
        r
    }
}

pub fn rotate(v: [f32; 2], a: f32) -> [f32; 2] {
    let (s, c) = a.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

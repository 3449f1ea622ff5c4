//! Scene layouts: what is on the table at reset, sampled per task from the episode seed, and
//! the privileged view of the current state that scripted experts read.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::task::Task;

/// Half side of a square block (m).
pub(crate) const BLOCK_HALF: f32 = 0.035;
/// Radius of the handover ball (m).
pub(crate) const BALL_RADIUS: f32 = 0.03;
/// Radius of the gripper's palm collider (m).
pub(crate) const GRIPPER_RADIUS: f32 = 0.03;
/// Half side of a zone (m).
pub(crate) const ZONE_HALF: f32 = 0.1;
/// Half side of the bin (m).
pub(crate) const BIN_HALF: f32 = 0.11;
/// Marker radius (m).
pub(crate) const MARKER_RADIUS: f32 = 0.03;

/// A named object color, used in instructions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NamedColor {
    /// Red.
    Red,
    /// Green.
    Green,
    /// Blue.
    Blue,
    /// Yellow.
    Yellow,
}

impl NamedColor {
    /// Every named color.
    pub const ALL: [NamedColor; 4] = [
        NamedColor::Red,
        NamedColor::Green,
        NamedColor::Blue,
        NamedColor::Yellow,
    ];

    /// The word used in instructions.
    pub fn name(&self) -> &'static str {
        match self {
            NamedColor::Red => "red",
            NamedColor::Green => "green",
            NamedColor::Blue => "blue",
            NamedColor::Yellow => "yellow",
        }
    }

    /// Rendered RGB.
    pub fn rgb(&self) -> [u8; 3] {
        match self {
            NamedColor::Red => [215, 40, 40],
            NamedColor::Green => [40, 170, 60],
            NamedColor::Blue => [40, 80, 215],
            NamedColor::Yellow => [235, 200, 30],
        }
    }
}

/// What kind of movable object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ObjectShape {
    /// A square block (rotation locked, table friction).
    Block,
    /// A low-friction ball (slides until caught or stopped by a wall).
    Ball,
}

/// A movable object at reset.
#[derive(Debug, Clone)]
pub(crate) struct ObjectSpec {
    pub color: NamedColor,
    pub shape: ObjectShape,
    pub pos: [f32; 2],
    pub vel: [f32; 2],
}

impl ObjectSpec {
    pub fn radius(&self) -> f32 {
        match self.shape {
            ObjectShape::Block => BLOCK_HALF,
            ObjectShape::Ball => BALL_RADIUS,
        }
    }

    /// Velocity decay rate from table friction (1/s).
    pub fn friction(&self) -> f32 {
        match self.shape {
            ObjectShape::Block => 8.0,
            ObjectShape::Ball => 0.15,
        }
    }
}

/// An axis-aligned target region (zone or bin).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Region {
    pub color: Option<NamedColor>,
    pub center: [f32; 2],
    pub half: f32,
}

impl Region {
    /// Whether `p` lies inside, at least `margin` from the border.
    pub fn contains(&self, p: [f32; 2], margin: f32) -> bool {
        let h = self.half - margin;
        (p[0] - self.center[0]).abs() <= h && (p[1] - self.center[1]).abs() <= h
    }
}

/// A conveyor belt: a horizontal band moving along x.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Belt {
    pub y_min: f32,
    pub y_max: f32,
    /// Signed belt speed along x (m/s).
    pub speed: f32,
}

impl Belt {
    pub fn carries(&self, p: [f32; 2]) -> bool {
        p[1] >= self.y_min && p[1] <= self.y_max && p[0] > 0.0 && p[0] < 1.0
    }
}

/// A visual-only distractor shape (layout perturbation); it never collides.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Distractor {
    pub pos: [f32; 2],
    pub radius: f32,
    pub rgb: [u8; 3],
    pub triangle: bool,
}

/// Everything placed at reset.
#[derive(Debug, Clone)]
pub(crate) struct SceneSpec {
    pub task: Task,
    pub objects: Vec<ObjectSpec>,
    pub markers: Vec<(NamedColor, [f32; 2])>,
    pub zones: Vec<Region>,
    pub bin: Option<Region>,
    pub belt: Option<Belt>,
    pub distractors: Vec<Distractor>,
    pub gripper_start: [f32; 2],
    pub gripper_opening: f32,
    /// Index into `objects` of the object the instruction names.
    pub target_object: Option<usize>,
    /// Index into `markers` of the reach target.
    pub target_marker: Option<usize>,
    /// Index into `zones` of the goal zone.
    pub target_zone: Option<usize>,
}

impl SceneSpec {
    /// The canonical (unperturbed) instruction.
    pub fn instruction(&self) -> String {
        let object = self.target_object.map(|i| self.objects[i].color.name());
        let zone = self
            .target_zone
            .and_then(|i| self.zones[i].color)
            .map(|c| c.name());
        match self.task {
            Task::Reach => format!(
                "reach the {} marker",
                self.markers[self.target_marker.unwrap_or(0)].0.name()
            ),
            Task::Push => format!(
                "push the {} block into the {} zone",
                object.unwrap_or("?"),
                zone.unwrap_or("?")
            ),
            Task::PickPlace => format!(
                "pick up the {} block and place it in the bin",
                object.unwrap_or("?")
            ),
            Task::ConveyorPick => format!(
                "pick the {} block from the conveyor and place it on the {} zone",
                object.unwrap_or("?"),
                zone.unwrap_or("?")
            ),
            Task::Handover => format!("catch the {} ball and hold it still", object.unwrap_or("?")),
        }
    }

    /// Words that fill the instruction template, for paraphrasing.
    pub fn instruction_slots(&self) -> (String, String) {
        let object = match self.task {
            Task::Reach => self.markers[self.target_marker.unwrap_or(0)].0.name(),
            _ => self
                .target_object
                .map(|i| self.objects[i].color.name())
                .unwrap_or("?"),
        };
        let zone = self
            .target_zone
            .and_then(|i| self.zones[i].color)
            .map(|c| c.name())
            .unwrap_or("?");
        (object.to_string(), zone.to_string())
    }

    /// Disks occupied at reset (center, radius), used to keep layouts apart.
    fn footprints(&self) -> Vec<([f32; 2], f32)> {
        let mut out = Vec::new();
        out.extend(self.objects.iter().map(|o| (o.pos, o.radius())));
        out.extend(self.markers.iter().map(|m| (m.1, MARKER_RADIUS)));
        out.extend(self.zones.iter().map(|z| (z.center, z.half * 1.42)));
        out.extend(self.bin.iter().map(|z| (z.center, z.half * 1.42)));
        out
    }
}

pub(crate) fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn uniform2(rng: &mut ChaCha8Rng, lo: [f32; 2], hi: [f32; 2]) -> [f32; 2] {
    [
        rng.random_range(lo[0]..hi[0]),
        rng.random_range(lo[1]..hi[1]),
    ]
}

/// Sample a point in the box that keeps `clearance` from every disk in `taken`.
fn place(
    rng: &mut ChaCha8Rng,
    lo: [f32; 2],
    hi: [f32; 2],
    radius: f32,
    taken: &[([f32; 2], f32)],
    gap: f32,
) -> [f32; 2] {
    let mut best = uniform2(rng, lo, hi);
    let mut best_clearance = f32::NEG_INFINITY;
    // Rejection sampling with a fixed budget; the best candidate wins if none is clear, so the
    // number of random draws (and hence determinism) never depends on timing.
    for _ in 0..64 {
        let p = uniform2(rng, lo, hi);
        let clearance = taken
            .iter()
            .map(|(q, r)| dist(p, *q) - r - radius)
            .fold(f32::INFINITY, f32::min);
        if clearance >= gap {
            return p;
        }
        if clearance > best_clearance {
            best = p;
            best_clearance = clearance;
        }
    }
    best
}

fn pick_colors(rng: &mut ChaCha8Rng, n: usize) -> Vec<NamedColor> {
    let mut colors = NamedColor::ALL.to_vec();
    // Fisher-Yates with the seeded RNG.
    for i in (1..colors.len()).rev() {
        let j = rng.random_range(0..=i);
        colors.swap(i, j);
    }
    colors.truncate(n);
    colors
}

fn block(color: NamedColor, pos: [f32; 2]) -> ObjectSpec {
    ObjectSpec {
        color,
        shape: ObjectShape::Block,
        pos,
        vel: [0.0, 0.0],
    }
}

/// Distance from `p` to the segment `a`–`b`.
fn segment_distance(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist(p, [a[0] + t * ab[0], a[1] + t * ab[1]])
}

/// Sample the unperturbed scene of `task` from its scene RNG.
pub(crate) fn sample_scene(task: Task, rng: &mut ChaCha8Rng) -> SceneSpec {
    let mut scene = SceneSpec {
        task,
        objects: Vec::new(),
        markers: Vec::new(),
        zones: Vec::new(),
        bin: None,
        belt: None,
        distractors: Vec::new(),
        gripper_start: [0.5, 0.5],
        gripper_opening: 1.0,
        target_object: None,
        target_marker: None,
        target_zone: None,
    };
    let (lo, hi) = ([0.15, 0.15], [0.85, 0.85]);
    match task {
        Task::Reach => {
            scene.gripper_start = uniform2(rng, [0.3, 0.3], [0.7, 0.7]);
            let mut taken = vec![(scene.gripper_start, 0.1)];
            for color in pick_colors(rng, 3) {
                let p = place(rng, lo, hi, MARKER_RADIUS, &taken, 0.12);
                taken.push((p, MARKER_RADIUS));
                scene.markers.push((color, p));
            }
            scene.target_marker = Some(rng.random_range(0..3));
        }
        Task::Push => {
            let colors = pick_colors(rng, 4);
            let zone_a = uniform2(rng, [0.15, 0.15], [0.35, 0.85]);
            let zone_b = uniform2(rng, [0.65, 0.15], [0.85, 0.85]);
            let (za, zb) = if rng.random_bool(0.5) {
                (zone_a, zone_b)
            } else {
                (zone_b, zone_a)
            };
            for (c, center) in [(colors[0], za), (colors[1], zb)] {
                scene.zones.push(Region {
                    color: Some(c),
                    center,
                    half: ZONE_HALF,
                });
            }
            scene.target_zone = Some(rng.random_range(0..2));
            let goal = scene.zones[scene.target_zone.unwrap()].center;
            let taken = scene.footprints();
            // The target block starts mid-table, at least 0.25 m from its goal.
            let mut target = place(rng, [0.3, 0.25], [0.7, 0.75], BLOCK_HALF, &taken, 0.04);
            for _ in 0..16 {
                if dist(target, goal) >= 0.25 {
                    break;
                }
                target = place(rng, [0.3, 0.25], [0.7, 0.75], BLOCK_HALF, &taken, 0.04);
            }
            scene.objects.push(block(colors[2], target));
            let mut taken = scene.footprints();
            taken.push((goal, 0.0));
            // The distractor block stays off the pushing corridor.
            let mut other = place(rng, lo, hi, BLOCK_HALF, &taken, 0.06);
            for _ in 0..32 {
                if segment_distance(other, target, goal) > 0.16 && dist(other, target) > 0.2 {
                    break;
                }
                other = place(rng, lo, hi, BLOCK_HALF, &taken, 0.06);
            }
            scene.objects.push(block(colors[3], other));
            scene.target_object = Some(0);
            let taken = scene.footprints();
            scene.gripper_start = place(rng, lo, hi, GRIPPER_RADIUS, &taken, 0.05);
        }
        Task::PickPlace => {
            let colors = pick_colors(rng, 2);
            let center = uniform2(rng, [0.2, 0.2], [0.8, 0.8]);
            scene.bin = Some(Region {
                color: None,
                center,
                half: BIN_HALF,
            });
            for c in colors {
                let taken = scene.footprints();
                let p = place(rng, lo, hi, BLOCK_HALF, &taken, 0.08);
                scene.objects.push(block(c, p));
            }
            scene.target_object = Some(rng.random_range(0..2));
            let taken = scene.footprints();
            scene.gripper_start = place(rng, lo, hi, GRIPPER_RADIUS, &taken, 0.03);
        }
        Task::ConveyorPick => {
            let colors = pick_colors(rng, 3);
            let speed =
                rng.random_range(0.04..0.12) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let belt = Belt {
                y_min: 0.68,
                y_max: 0.84,
                speed,
            };
            scene.belt = Some(belt);
            let start_x = if speed > 0.0 {
                rng.random_range(0.06..0.2)
            } else {
                rng.random_range(0.8..0.94)
            };
            scene.objects.push(ObjectSpec {
                color: colors[0],
                shape: ObjectShape::Block,
                pos: [start_x, 0.76],
                vel: [speed, 0.0],
            });
            let left = uniform2(rng, [0.15, 0.15], [0.35, 0.4]);
            let right = uniform2(rng, [0.65, 0.15], [0.85, 0.4]);
            for (c, center) in [(colors[1], left), (colors[2], right)] {
                scene.zones.push(Region {
                    color: Some(c),
                    center,
                    half: ZONE_HALF,
                });
            }
            scene.target_zone = Some(rng.random_range(0..2));
            scene.target_object = Some(0);
            scene.gripper_start = uniform2(rng, [0.3, 0.35], [0.7, 0.55]);
        }
        Task::Handover => {
            let color = pick_colors(rng, 1)[0];
            scene.gripper_start = uniform2(rng, [0.35, 0.3], [0.65, 0.55]);
            // Enter from the top, left or right edge, aimed at the gripper ± a small angle.
            let edge = rng.random_range(0..3);
            let start = match edge {
                0 => [rng.random_range(0.2..0.8), 0.95],
                1 => [0.05, rng.random_range(0.45..0.9)],
                _ => [0.95, rng.random_range(0.45..0.9)],
            };
            let to = [
                scene.gripper_start[0] - start[0],
                scene.gripper_start[1] - start[1],
            ];
            let angle = to[1].atan2(to[0]) + rng.random_range(-0.25..0.25);
            let speed = rng.random_range(0.18..0.32);
            scene.objects.push(ObjectSpec {
                color,
                shape: ObjectShape::Ball,
                pos: start,
                vel: [speed * angle.cos(), speed * angle.sin()],
            });
            scene.target_object = Some(0);
        }
    }
    scene
}

/// Layout perturbation: shift every placed thing by one random offset (halved until the
/// layout stays on the table) and add visual-only distractor shapes.
pub(crate) fn perturb_layout(scene: &mut SceneSpec, strength: f32, rng: &mut ChaCha8Rng) {
    let mut shift = [
        rng.random_range(-1.0f32..1.0) * 0.08 * strength,
        rng.random_range(-1.0f32..1.0) * 0.08 * strength,
    ];
    let fits = |scene: &SceneSpec, s: [f32; 2]| {
        let inside = |p: [f32; 2], r: f32| {
            p[0] + s[0] - r >= 0.02
                && p[0] + s[0] + r <= 0.98
                && p[1] + s[1] - r >= 0.02
                && p[1] + s[1] + r <= 0.98
        };
        scene.objects.iter().all(|o| inside(o.pos, o.radius()))
            && scene.markers.iter().all(|m| inside(m.1, MARKER_RADIUS))
            && scene.zones.iter().all(|z| inside(z.center, z.half))
            && scene.bin.iter().all(|z| inside(z.center, z.half))
            && inside(scene.gripper_start, GRIPPER_RADIUS)
    };
    for _ in 0..4 {
        if fits(scene, shift) {
            break;
        }
        shift = [shift[0] * 0.5, shift[1] * 0.5];
    }
    if !fits(scene, shift) {
        shift = [0.0, 0.0];
    }
    let add = |p: &mut [f32; 2]| {
        p[0] += shift[0];
        p[1] += shift[1];
    };
    // The conveyor block rides a fixed belt: shift only along the belt.
    for o in &mut scene.objects {
        if scene.belt.is_some() {
            o.pos[0] += shift[0];
        } else {
            add(&mut o.pos);
        }
    }
    scene.markers.iter_mut().for_each(|m| add(&mut m.1));
    scene.zones.iter_mut().for_each(|z| add(&mut z.center));
    scene.bin.iter_mut().for_each(|z| add(&mut z.center));
    add(&mut scene.gripper_start);

    let count = 1 + (3.0 * strength).round() as usize;
    const PALETTE: [[u8; 3]; 4] = [[150, 60, 190], [90, 90, 90], [40, 190, 200], [240, 130, 30]];
    for _ in 0..count {
        let taken = scene.footprints();
        let radius = rng.random_range(0.02..0.035);
        let pos = place(rng, [0.08, 0.08], [0.92, 0.92], radius, &taken, 0.02);
        scene.distractors.push(Distractor {
            pos,
            radius,
            rgb: PALETTE[rng.random_range(0..PALETTE.len())],
            triangle: rng.random_bool(0.5),
        });
    }
}

/// The state of one movable object, for experts and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectState {
    /// Position (m).
    pub pos: [f32; 2],
    /// Velocity (m/s).
    pub vel: [f32; 2],
    /// Whether the gripper holds it.
    pub held: bool,
    /// Whether it fell off the table end of a conveyor (and is gone).
    pub removed: bool,
}

/// Privileged simulator state: what a scripted expert may read (a policy sees only images
/// and the state vector).
#[derive(Debug, Clone)]
pub struct Privileged {
    /// Gripper position (m).
    pub gripper_pos: [f32; 2],
    /// Gripper velocity (m/s).
    pub gripper_vel: [f32; 2],
    /// Gripper opening, 1 open, 0 closed.
    pub opening: f32,
    /// Index of the held object, if any.
    pub held: Option<usize>,
    /// Every movable object.
    pub objects: Vec<ObjectState>,
    /// The instructed object.
    pub target_object: Option<usize>,
    /// Goal position: reach marker, zone or bin center.
    pub goal: Option<[f32; 2]>,
    /// Belt velocity along x (m/s), for the conveyor task.
    pub belt_speed: Option<f32>,
    /// Control steps taken.
    pub step: u32,
}

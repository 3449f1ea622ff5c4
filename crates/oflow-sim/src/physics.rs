//! Contact dynamics on rapier2d: walls, a kinematic gripper, dynamic blocks and balls.
//!
//! Top-down, so there is no gravity: table friction is an explicit per-object velocity decay
//! and a conveyor drives the objects on it toward the belt velocity. A grasp turns the object
//! kinematic and carries it at a fixed offset; a release hands it back to the solver with the
//! gripper's velocity. An open gripper hovers (no collider); a closed empty gripper pushes.

use rapier2d::math::Vector;
use rapier2d::prelude::*;

use crate::scene::{Belt, GRIPPER_RADIUS, ObjectShape, SceneSpec};
use crate::{CONTROL_HZ, MAX_SPEED, SUBSTEPS};

/// The gripper closes on an object whose center is within this distance (m).
pub(crate) const GRASP_RADIUS: f32 = 0.045;
/// Opening change per control step (a full close takes three steps).
const OPENING_RATE: f32 = 0.34;
/// A closing gripper grasps when its opening crosses this value.
pub(crate) const GRASP_OPENING: f32 = 0.35;
/// A closed gripper collides (pushes) below this opening.
const CONTACT_OPENING: f32 = 0.5;
/// How fast a belt entrains the objects on it (1/s).
const BELT_GRIP: f32 = 20.0;

pub(crate) struct Physics {
    world: PhysicsWorld,
    gripper: RigidBodyHandle,
    gripper_collider: ColliderHandle,
    objects: Vec<RigidBodyHandle>,
    friction: Vec<f32>,
    removed: Vec<bool>,
    belt: Option<Belt>,
    /// Belt travel so far (m), for drawing its moving chevrons.
    pub belt_travel: f32,
    pub gripper_pos: Vector,
    pub gripper_vel: Vector,
    pub opening: f32,
    held: Option<(usize, Vector)>,
    /// Each object's distance (m) from the gripper when the last step's closing tried to
    /// grasp (`None` when the step made no attempt): what tells a grasp closed too far away.
    pub last_grasp_attempt: Option<Vec<f32>>,
}

impl Physics {
    pub fn new(scene: &SceneSpec) -> Self {
        let mut world = PhysicsWorld {
            gravity: Vector::ZERO,
            ..PhysicsWorld::default()
        };
        world.integration_parameters.dt = 1.0 / (CONTROL_HZ * SUBSTEPS) as f32;
        // Walls around the unit table.
        let t = 0.05;
        for (center, half) in [
            (Vector::new(0.5, -t), Vector::new(0.5 + 2.0 * t, t)),
            (Vector::new(0.5, 1.0 + t), Vector::new(0.5 + 2.0 * t, t)),
            (Vector::new(-t, 0.5), Vector::new(t, 0.5 + 2.0 * t)),
            (Vector::new(1.0 + t, 0.5), Vector::new(t, 0.5 + 2.0 * t)),
        ] {
            world.insert(
                RigidBodyBuilder::fixed().translation(center),
                ColliderBuilder::cuboid(half.x, half.y)
                    .restitution(0.6)
                    .friction(0.2),
            );
        }
        let start = Vector::new(scene.gripper_start[0], scene.gripper_start[1]);
        let (gripper, gripper_collider) = world.insert(
            RigidBodyBuilder::kinematic_position_based().translation(start),
            ColliderBuilder::ball(GRIPPER_RADIUS).friction(0.3),
        );
        let mut objects = Vec::new();
        let mut friction = Vec::new();
        for o in &scene.objects {
            let collider = match o.shape {
                ObjectShape::Block => ColliderBuilder::cuboid(o.radius(), o.radius()),
                ObjectShape::Ball => ColliderBuilder::ball(o.radius()),
            }
            .density(400.0)
            .friction(0.4)
            .restitution(if o.shape == ObjectShape::Ball {
                0.5
            } else {
                0.1
            });
            let (handle, _) = world.insert(
                RigidBodyBuilder::dynamic()
                    .translation(Vector::new(o.pos[0], o.pos[1]))
                    .linvel(Vector::new(o.vel[0], o.vel[1]))
                    .lock_rotations()
                    // A sleeping body ignores a kinematic pusher; the scenes are tiny.
                    .can_sleep(false)
                    .ccd_enabled(true),
                collider,
            );
            objects.push(handle);
            friction.push(o.friction());
        }
        let mut physics = Self {
            world,
            gripper,
            gripper_collider,
            removed: vec![false; objects.len()],
            objects,
            friction,
            belt: scene.belt,
            belt_travel: 0.0,
            gripper_pos: start,
            gripper_vel: Vector::ZERO,
            opening: scene.gripper_opening,
            held: None,
            last_grasp_attempt: None,
        };
        physics.update_gripper_collider();
        physics
    }

    pub fn held(&self) -> Option<usize> {
        self.held.map(|(i, _)| i)
    }

    pub fn is_removed(&self, i: usize) -> bool {
        self.removed[i]
    }

    pub fn object_count(&self) -> usize {
        self.objects.len()
    }

    pub fn object_pos(&self, i: usize) -> Vector {
        self.world.bodies[self.objects[i]].translation()
    }

    pub fn object_vel(&self, i: usize) -> Vector {
        if self.held() == Some(i) {
            return self.gripper_vel;
        }
        self.world.bodies[self.objects[i]].linvel()
    }

    fn update_gripper_collider(&mut self) {
        let pushing = self.opening < CONTACT_OPENING && self.held.is_none();
        self.world.colliders[self.gripper_collider].set_enabled(pushing);
    }

    /// One control step: `action` is already clamped to [-1, 1].
    pub fn step(&mut self, action: [f32; 3]) {
        let close = action[2] > 0.0;
        let previous_opening = self.opening;
        self.last_grasp_attempt = None;
        self.opening = if close {
            (self.opening - OPENING_RATE).max(0.0)
        } else {
            (self.opening + OPENING_RATE).min(1.0)
        };
        if close && previous_opening > GRASP_OPENING && self.opening <= GRASP_OPENING {
            self.try_grasp();
        }
        if !close && self.opening >= CONTACT_OPENING {
            self.release();
        }
        self.update_gripper_collider();

        let velocity = Vector::new(action[0], action[1]) * MAX_SPEED;
        let h = self.world.integration_parameters.dt;
        let start = self.gripper_pos;
        for _ in 0..SUBSTEPS {
            let lo = GRIPPER_RADIUS;
            let hi = 1.0 - GRIPPER_RADIUS;
            let next =
                (self.gripper_pos + velocity * h).clamp(Vector::splat(lo), Vector::splat(hi));
            self.world.bodies[self.gripper].set_next_kinematic_translation(next);
            if let Some((i, offset)) = self.held {
                self.world.bodies[self.objects[i]].set_next_kinematic_translation(next + offset);
            }
            self.gripper_pos = next;
            self.drive_objects(h);
            self.world.step();
        }
        self.gripper_vel = (self.gripper_pos - start) * CONTROL_HZ as f32;
        if let Some(belt) = self.belt {
            self.belt_travel += belt.speed / CONTROL_HZ as f32;
        }
        self.drop_off_belt_ends();
    }

    /// Table friction and belt drive on every free object.
    fn drive_objects(&mut self, h: f32) {
        for i in 0..self.objects.len() {
            if self.removed[i] || self.held() == Some(i) {
                continue;
            }
            let body = &mut self.world.bodies[self.objects[i]];
            let p = body.translation();
            let v = body.linvel();
            let v = match self.belt {
                Some(belt) if belt.carries([p.x, p.y]) => {
                    let target = Vector::new(belt.speed, 0.0);
                    v + (target - v) * (BELT_GRIP * h).min(1.0)
                }
                _ => v * (1.0 - self.friction[i] * h).max(0.0),
            };
            body.set_linvel(v, true);
        }
    }

    /// An object carried past either end of a belt falls off the table.
    fn drop_off_belt_ends(&mut self) {
        let Some(belt) = self.belt else { return };
        for i in 0..self.objects.len() {
            if self.removed[i] || self.held() == Some(i) {
                continue;
            }
            let p = self.object_pos(i);
            let on_band = p.y >= belt.y_min && p.y <= belt.y_max;
            if on_band && (p.x < 0.045 || p.x > 0.955) {
                self.removed[i] = true;
                let body = &mut self.world.bodies[self.objects[i]];
                body.set_enabled(false);
            }
        }
    }

    fn try_grasp(&mut self) {
        let distances: Vec<f32> = (0..self.objects.len())
            .map(|i| (self.object_pos(i) - self.gripper_pos).length())
            .collect();
        let mut best: Option<(usize, f32)> = None;
        for (i, &d) in distances.iter().enumerate() {
            if self.removed[i] {
                continue;
            }
            if d <= GRASP_RADIUS && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
        if let Some((i, _)) = best {
            let offset = self.object_pos(i) - self.gripper_pos;
            let body = &mut self.world.bodies[self.objects[i]];
            body.set_body_type(RigidBodyType::KinematicPositionBased, true);
            self.held = Some((i, offset));
        }
        self.last_grasp_attempt = Some(distances);
    }

    fn release(&mut self) {
        if let Some((i, _)) = self.held.take() {
            let body = &mut self.world.bodies[self.objects[i]];
            body.set_body_type(RigidBodyType::Dynamic, true);
            body.set_linvel(self.gripper_vel, true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{ObjectShape, ObjectSpec, SceneSpec};
    use crate::{NamedColor, Task};

    fn scene_with_block(gripper: [f32; 2], block: [f32; 2]) -> SceneSpec {
        SceneSpec {
            task: Task::Push,
            objects: vec![ObjectSpec {
                color: NamedColor::Red,
                shape: ObjectShape::Block,
                pos: block,
                vel: [0.0, 0.0],
            }],
            markers: vec![],
            zones: vec![],
            bin: None,
            belt: None,
            distractors: vec![],
            gripper_start: gripper,
            gripper_opening: 1.0,
            target_object: Some(0),
            target_marker: None,
            target_zone: None,
        }
    }

    #[test]
    fn closed_gripper_pushes_and_open_gripper_hovers() {
        let mut physics = Physics::new(&scene_with_block([0.3, 0.5], [0.5, 0.5]));
        for _ in 0..12 {
            physics.step([0.6, 0.0, 1.0]);
        }
        let pushed = physics.object_pos(0).x;
        assert!(
            pushed > 0.55,
            "closed gripper should push the block, it is at {pushed}"
        );

        let mut physics = Physics::new(&scene_with_block([0.3, 0.5], [0.5, 0.5]));
        for _ in 0..12 {
            physics.step([0.6, 0.0, -1.0]);
        }
        assert!(
            (physics.object_pos(0).x - 0.5).abs() < 1e-4,
            "open gripper passes over"
        );
    }

    #[test]
    fn grasp_carries_and_release_drops() {
        let mut physics = Physics::new(&scene_with_block([0.5, 0.5], [0.51, 0.5]));
        for _ in 0..3 {
            physics.step([0.0, 0.0, 1.0]);
        }
        assert_eq!(physics.held(), Some(0));
        for _ in 0..5 {
            physics.step([0.0, 1.0, 1.0]);
        }
        let p = physics.object_pos(0);
        assert!(
            (p.y - 0.75).abs() < 1e-3 && (p.x - 0.51).abs() < 1e-3,
            "carried to {p:?}"
        );
        for _ in 0..3 {
            physics.step([0.0, 0.0, -1.0]);
        }
        assert_eq!(physics.held(), None);
    }
}

//! Scripted experts: one state machine per task over the privileged state, with injected
//! noise (per-episode speed, Gaussian action noise, short hesitations) so demonstrations are
//! diverse. Noise is only added while moving freely, never while grasping, releasing or
//! holding still, so the experts stay reliable.
//!
//! Optionally ([`Expert::with_injection`]) the expert also demonstrates recovery, as in DART
//! (Laskey et al., 2017): the action *executed* gets extra motion noise in every phase and, near
//! the target, an occasional premature close of the gripper, while the action *recorded*
//! ([`Expert::act_and_label`]) is what the expert wanted at the state it reached. A policy
//! trained on such demonstrations has seen states off the expert's narrow path, and what to
//! do from them.
//!
//! [`Expert::intended`] labels states that something else (a policy) reached, for DAgger: the
//! expert follows the episode without acting in it.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::env::{Env, EnvConfig, STREAM_EXPERT, STREAM_INJECTION, stream};
use crate::physics::{GRASP_OPENING, GRASP_RADIUS};
use crate::scene::{BLOCK_HALF, GRIPPER_RADIUS, Privileged, dist};
use crate::task::Task;
use crate::{CONTROL_HZ, MAX_SPEED};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Move to the object (or behind it, for pushing).
    Approach,
    /// Push along the goal direction.
    Push,
    /// Close on the object.
    Close,
    /// Open again after a missed grasp.
    Reopen,
    /// Carry the held object to the goal.
    Carry,
    /// Open and let go.
    Release,
    /// Back off after releasing.
    Retreat,
}

/// A scripted expert for one episode.
pub struct Expert {
    task: Task,
    rng: ChaCha8Rng,
    phase: Phase,
    speed: f32,
    noise: f32,
    pause: u32,
    injection: Injection,
    injection_rng: ChaCha8Rng,
    /// Steps left of an injected premature close.
    slip: u32,
}

/// What [`Expert::with_injection`] adds to the executed actions (defaults: nothing).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Injection {
    /// Standard deviation of Gaussian noise added to both motion components of every executed
    /// action in every phase except deliberate stops (actions are in [−1, 1] of the maximum
    /// speed).
    pub motion_std: f32,
    /// Probability per step, while the gripper is within 0.1 m of the target and the expert
    /// keeps it open, of closing it for a few steps against the expert's will.
    pub grip_slip: f32,
}

impl Injection {
    /// Whether it changes anything.
    pub fn is_active(&self) -> bool {
        self.motion_std > 0.0 || self.grip_slip > 0.0
    }
}

type V = [f32; 2];

fn sub(a: V, b: V) -> V {
    [a[0] - b[0], a[1] - b[1]]
}
fn add(a: V, b: V) -> V {
    [a[0] + b[0], a[1] + b[1]]
}
fn scale(a: V, s: f32) -> V {
    [a[0] * s, a[1] * s]
}
fn norm(a: V) -> f32 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}
fn unit(a: V) -> V {
    let n = norm(a);
    if n > 1e-9 {
        scale(a, 1.0 / n)
    } else {
        [0.0, 0.0]
    }
}
fn dot(a: V, b: V) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}

/// One standard normal draw (Box–Muller) from `rng`.
fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// The action of a motion and a grip command, the motion clamped to the action range.
fn action(motion: V, grip: f32) -> [f32; 3] {
    [motion[0].clamp(-1.0, 1.0), motion[1].clamp(-1.0, 1.0), grip]
}

/// Velocity command toward `to`: covers 70 % of the remaining distance per step, at most
/// `max` of full speed.
fn toward(from: V, to: V, max: f32) -> V {
    let delta = sub(to, from);
    let wanted = norm(delta) * 0.7 * CONTROL_HZ as f32 / MAX_SPEED;
    scale(unit(delta), wanted.min(max))
}

/// Earliest time at which the gripper, moving at `reach` of full speed, can meet an object
/// following `path(t)`; `None` if not within `horizon` seconds.
fn intercept(gripper: V, reach: f32, horizon: f32, path: impl Fn(f32) -> V) -> Option<(f32, V)> {
    let mut t = 0.0;
    while t <= horizon {
        let p = path(t);
        if dist(p, gripper) <= reach * MAX_SPEED * t {
            return Some((t, p));
        }
        t += 0.05;
    }
    None
}

impl Expert {
    /// The expert for the episode `config` describes (its noise derives from the same seed).
    pub fn new(config: &EnvConfig) -> Self {
        let mut rng = stream(config.seed, STREAM_EXPERT);
        let speed = rng.random_range(0.7..1.0);
        let noise = rng.random_range(0.05..0.2);
        Self {
            task: config.task,
            rng,
            phase: Phase::Approach,
            speed,
            noise,
            pause: 0,
            injection: Injection::default(),
            injection_rng: stream(config.seed, STREAM_INJECTION),
            slip: 0,
        }
    }

    /// Inject recovery noise into the executed actions (see the module docs). Its draws come
    /// from a stream of their own, so the expert's own behaviour for a seed is unchanged.
    pub fn with_injection(mut self, injection: Injection) -> Self {
        self.injection = injection;
        self
    }

    /// The action to execute and the action to record. Without injection both are
    /// [`Expert::act`]'s action. With it, the label is the expert's intended action at this
    /// state (its per-episode speed included, its hesitations and noise left out) and the
    /// executed action adds the injected noise.
    pub fn act_and_label(&mut self, env: &Env) -> ([f32; 3], [f32; 3]) {
        let s = env.privileged();
        let (motion, grip, free) = self.decide(&s);
        let executed_motion = if free { self.perturb(motion) } else { motion };
        let executed = action(executed_motion, grip);
        if !self.injection.is_active() {
            return (executed, executed);
        }
        let intended = self.intended_motion(motion, free);
        let label = action(intended, grip);
        let std = self.injection.motion_std;
        let mut noisy = executed;
        // A deliberate stop (holding the ball still, releasing) stays a stop: the success of
        // a handover is holding still.
        let stopping = norm(intended) < 1e-6;
        if std > 0.0 && !stopping {
            for v in noisy.iter_mut().take(2) {
                *v = (*v + gaussian(&mut self.injection_rng) * std).clamp(-1.0, 1.0);
            }
        }
        let near = s
            .target_object
            .map(|i| dist(s.objects[i].pos, s.gripper_pos) < 0.1)
            .unwrap_or(false);
        if self.slip > 0 {
            self.slip -= 1;
            noisy[2] = 1.0;
        } else if near
            && grip < 0.0
            && self.injection.grip_slip > 0.0
            && self
                .injection_rng
                .random_bool(self.injection.grip_slip as f64)
        {
            self.slip = self.injection_rng.random_range(1..=3);
            noisy[2] = 1.0;
        }
        (noisy, label)
    }

    /// The action the expert wants at the current state of `env` when something else drives:
    /// its per-episode speed, without its hesitations, noise or injection. It advances the
    /// state machine as [`Expert::act`] does, so call it once per step, and first sets the
    /// phase from the state wherever the driver did what this expert would not have (see
    /// `observe`). This is the label DAgger (Ross et al., 2011) records while a policy acts.
    pub fn intended(&mut self, env: &Env) -> [f32; 3] {
        let s = env.privileged();
        self.observe(&s);
        let (motion, grip, free) = self.decide(&s);
        action(self.intended_motion(motion, free), grip)
    }

    /// Set the phase from the state where the state contradicts it. A driver that is not this
    /// expert closes, pushes and lets go where the expert would not have, and the state
    /// machine alone would then label against what the gripper is doing: an "open" at every
    /// step of a closing about to catch the ball (its Close phase starts only at its own,
    /// tighter, distance), or "go behind the block" while the block is already being pushed
    /// along its line. So here:
    ///
    /// - a closing that can still grasp (the opening above the grasp opening, the object
    ///   within the grasp radius) is finished (Close), and any other partly closed empty
    ///   gripper reopens (Reopen);
    /// - holding the object means carrying it (`pick-place`, `conveyor-pick`);
    /// - in `push`, a gripper on the line behind the block, where Push would stay, pushes.
    ///
    /// On the expert's own path this changes nothing but the moment a missed grasp reopens.
    fn observe(&mut self, s: &Privileged) {
        let Some(i) = s.target_object else {
            return;
        };
        let object = s.objects[i];
        let q = s.gripper_pos;
        let holding = s.held == Some(i);
        let grasping = s.opening > GRASP_OPENING && dist(object.pos, q) <= GRASP_RADIUS;
        let partly_closed = !holding && s.opening < 0.99;
        let close_or_reopen = |phase: Phase| {
            if grasping && phase != Phase::Reopen {
                Phase::Close
            } else {
                Phase::Reopen
            }
        };
        match self.task {
            Task::Reach => {}
            Task::Push => {
                let Some(goal) = s.goal else {
                    return;
                };
                let dir = unit(sub(goal, object.pos));
                let perp = [-dir[1], dir[0]];
                let contact = GRIPPER_RADIUS + BLOCK_HALF;
                let rel = sub(q, object.pos);
                let (along, lateral) = (dot(rel, dir), dot(rel, perp));
                let on_line = lateral.abs() <= 0.022
                    && (-(contact + 0.045)..=-contact * 0.7).contains(&along);
                if self.phase == Phase::Approach && on_line {
                    self.phase = Phase::Push;
                }
            }
            Task::PickPlace | Task::ConveyorPick => match self.phase {
                // Letting go at the goal and backing off after it open the gripper on purpose;
                // Carry notices a lost object itself.
                Phase::Release | Phase::Retreat | Phase::Carry => {}
                _ if holding => self.phase = Phase::Carry,
                phase if partly_closed => self.phase = close_or_reopen(phase),
                _ => {}
            },
            Task::Handover => {
                if partly_closed {
                    self.phase = close_or_reopen(self.phase);
                }
            }
        }
    }

    /// A free motion at the episode's speed; deliberate motions (grasping, holding) as decided.
    fn intended_motion(&self, motion: V, free: bool) -> V {
        if free {
            scale(motion, self.speed)
        } else {
            motion
        }
    }

    /// The next action to execute for the current state of `env` (with injection, the noisy
    /// one: [`Expert::act_and_label`] also gives the action to record).
    pub fn act(&mut self, env: &Env) -> [f32; 3] {
        self.act_and_label(env).0
    }

    /// The task's state machine: motion, grip, and whether the motion is free (noise allowed).
    fn decide(&mut self, s: &Privileged) -> (V, f32, bool) {
        match self.task {
            Task::Reach => self.reach(s),
            Task::Push => self.push(s),
            Task::PickPlace => self.pick(s, None),
            Task::ConveyorPick => self.pick(s, s.belt_speed),
            Task::Handover => self.handover(s),
        }
    }

    /// Noise while moving freely: action jitter and an occasional short hesitation.
    fn perturb(&mut self, motion: V) -> V {
        if self.pause > 0 {
            self.pause -= 1;
            return [0.0, 0.0];
        }
        if self.rng.random_bool(0.02) {
            self.pause = self.rng.random_range(1..=3);
        }
        let n = [
            gaussian(&mut self.rng) * self.noise,
            gaussian(&mut self.rng) * self.noise,
        ];
        add(scale(motion, self.speed), n)
    }

    fn reach(&mut self, s: &Privileged) -> (V, f32, bool) {
        let goal = s.goal.unwrap_or(s.gripper_pos);
        let near = dist(goal, s.gripper_pos) < 0.06;
        (toward(s.gripper_pos, goal, 1.0), -1.0, !near)
    }

    fn push(&mut self, s: &Privileged) -> (V, f32, bool) {
        let (Some(i), Some(goal)) = (s.target_object, s.goal) else {
            return ([0.0, 0.0], 1.0, false);
        };
        let block = s.objects[i].pos;
        let q = s.gripper_pos;
        let dir = unit(sub(goal, block));
        let perp = [-dir[1], dir[0]];
        let contact = GRIPPER_RADIUS + BLOCK_HALF;
        let behind = sub(block, scale(dir, contact + 0.03));
        let rel = sub(q, block);
        let along = dot(rel, dir);
        let lateral = dot(rel, perp);
        if self.phase == Phase::Push && (lateral.abs() > 0.022 || along > -contact * 0.7) {
            self.phase = Phase::Approach;
        }
        if self.phase == Phase::Approach && dist(q, behind) < 0.015 {
            self.phase = Phase::Push;
        }
        match self.phase {
            Phase::Push => {
                // Push through the block's center, steering back onto the line behind it.
                let line = sub(block, scale(dir, contact));
                let correction = scale(perp, -dot(sub(q, line), perp) * 6.0);
                let remaining = dist(block, goal);
                let speed = if remaining < 0.05 { 0.25 } else { 0.5 };
                (add(scale(dir, speed), correction), 1.0, false)
            }
            _ => {
                // Go around the block rather than through it: first sideways to a lane clear
                // of it, then back along the lane until level with `behind`, then across.
                let side = if lateral >= 0.0 { 1.0 } else { -1.0 };
                let lane = contact + 0.05;
                let target = if along > -(contact + 0.01) {
                    if lateral.abs() < lane - 0.01 {
                        add(block, add(scale(dir, along), scale(perp, side * lane)))
                    } else {
                        add(
                            block,
                            add(scale(dir, -(contact + 0.03)), scale(perp, side * lane)),
                        )
                    }
                } else {
                    behind
                };
                let near = dist(q, target) < 0.05;
                (toward(q, target, 1.0), 1.0, !near)
            }
        }
    }

    /// Pick-and-place; with `belt_speed`, intercept the object riding the belt.
    fn pick(&mut self, s: &Privileged, belt_speed: Option<f32>) -> (V, f32, bool) {
        let (Some(i), Some(goal)) = (s.target_object, s.goal) else {
            return ([0.0, 0.0], -1.0, false);
        };
        let object = s.objects[i];
        let q = s.gripper_pos;
        let holding = s.held == Some(i);
        let vel = if belt_speed.is_some() && !holding {
            object.vel
        } else {
            [0.0, 0.0]
        };
        let step_dt = 1.0 / CONTROL_HZ as f32;
        match self.phase {
            Phase::Approach | Phase::Push => {
                let next = add(object.pos, scale(vel, step_dt));
                let target = if dist(q, object.pos) < 0.08 {
                    next
                } else {
                    intercept(q, 0.8 * self.speed, 6.0, |t| add(object.pos, scale(vel, t)))
                        .map(|(_, p)| p)
                        .unwrap_or(next)
                };
                let aligned = dist(q, object.pos) < if belt_speed.is_some() { 0.02 } else { 0.012 };
                if aligned && s.opening >= 0.99 {
                    self.phase = Phase::Close;
                }
                let near = dist(q, object.pos) < 0.08;
                (toward(q, target, 1.0), -1.0, !near)
            }
            Phase::Close => {
                if holding {
                    self.phase = Phase::Carry;
                } else if s.opening <= 0.0 {
                    self.phase = Phase::Reopen;
                }
                let next = add(object.pos, scale(vel, step_dt));
                (toward(q, next, 1.0), 1.0, false)
            }
            Phase::Reopen => {
                if s.opening >= 0.99 {
                    self.phase = Phase::Approach;
                }
                let next = add(object.pos, scale(vel, step_dt));
                (toward(q, next, 1.0), -1.0, false)
            }
            Phase::Carry => {
                if !holding {
                    self.phase = Phase::Approach;
                    return ([0.0, 0.0], -1.0, false);
                }
                let offset = sub(object.pos, q);
                let target = sub(goal, offset);
                if dist(q, target) < 0.015 {
                    self.phase = Phase::Release;
                }
                let near = dist(q, target) < 0.06;
                (toward(q, target, 1.0), 1.0, !near)
            }
            Phase::Release => {
                if !holding && s.opening >= 0.99 {
                    self.phase = Phase::Retreat;
                }
                ([0.0, 0.0], -1.0, false)
            }
            Phase::Retreat => {
                let away = add(q, scale(unit(sub(q, [0.5, 0.5])), 0.05));
                (toward(q, away, 0.3), -1.0, false)
            }
        }
    }

    fn handover(&mut self, s: &Privileged) -> (V, f32, bool) {
        let Some(i) = s.target_object else {
            return ([0.0, 0.0], -1.0, false);
        };
        let ball = s.objects[i];
        let q = s.gripper_pos;
        if s.held == Some(i) {
            return ([0.0, 0.0], 1.0, false);
        }
        // Constant-friction slide: p(t) = p + v (1 - e^{-ct}) / c.
        let c = 0.15f32;
        let path = |t: f32| add(ball.pos, scale(ball.vel, (1.0 - (-c * t).exp()) / c));
        let step_dt = 1.0 / CONTROL_HZ as f32;
        let next = path(step_dt);
        match self.phase {
            Phase::Close => {
                if s.opening <= 0.0 {
                    self.phase = Phase::Reopen;
                }
                (toward(q, next, 1.0), 1.0, false)
            }
            Phase::Reopen => {
                if s.opening >= 0.99 {
                    self.phase = Phase::Approach;
                }
                (toward(q, next, 1.0), -1.0, false)
            }
            _ => {
                let d = dist(q, ball.pos);
                let target = if d < 0.08 {
                    next
                } else {
                    intercept(q, 0.8 * self.speed, 4.0, path)
                        .map(|(_, p)| p)
                        .unwrap_or(next)
                };
                if d < 0.02 && s.opening >= 0.99 {
                    self.phase = Phase::Close;
                }
                (toward(q, target, 1.0), -1.0, d >= 0.08)
            }
        }
    }
}

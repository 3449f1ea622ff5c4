//! Behavioural tests of the simulator: determinism, expert reliability, perturbations.

use oflow_sim::{Env, EnvConfig, Expert, Perturbation, PerturbationKind, Task};

/// An expert episode: success, rendered frames, states and actions.
type Rollout = (bool, Vec<Vec<u8>>, Vec<[f32; 6]>, Vec<[f32; 3]>);

/// Run the expert to the end of the episode.
fn rollout(config: &EnvConfig, render: bool) -> Rollout {
    let mut env = Env::new(config.clone()).unwrap();
    let mut expert = Expert::new(config);
    let mut frames = Vec::new();
    let mut states = Vec::new();
    let mut actions = Vec::new();
    while !env.done() {
        if render {
            frames.push(env.render().rgb);
        }
        states.push(env.state());
        let action = expert.act(&env);
        actions.push(action);
        env.step(action).unwrap();
    }
    (env.success(), frames, states, actions)
}

#[test]
fn same_seed_gives_bit_identical_episodes() {
    for task in Task::ALL {
        let config = EnvConfig::new(task, 11);
        let a = rollout(&config, true);
        let b = rollout(&config, true);
        assert_eq!(a.1, b.1, "{task}: frames differ");
        assert_eq!(
            a.2.iter().map(|s| s.map(f32::to_bits)).collect::<Vec<_>>(),
            b.2.iter().map(|s| s.map(f32::to_bits)).collect::<Vec<_>>(),
            "{task}: states differ"
        );
        assert_eq!(a.3, b.3, "{task}: actions differ");
        let other = rollout(&EnvConfig::new(task, 12), true);
        assert_ne!(
            a.1[0], other.1[0],
            "{task}: different seeds, same first frame"
        );
    }
}

#[test]
fn experts_succeed_on_unperturbed_episodes() {
    // The benchmark measures 200 seeds per task; here 40 keeps the suite fast. The bound allows
    // two failures in 40 (95 %).
    for task in Task::ALL {
        let failures: Vec<u64> = (0..40)
            .filter(|&seed| !rollout(&EnvConfig::new(task, 1000 + seed), false).0)
            .map(|seed| 1000 + seed)
            .collect();
        assert!(
            failures.len() <= 2,
            "{task}: expert failed on seeds {failures:?}"
        );
    }
}

#[test]
fn perturbations_change_what_they_should_and_keep_tasks_solvable() {
    for task in Task::ALL {
        for kind in PerturbationKind::ALL {
            let mut solved = 0;
            let seeds = 0..6u64;
            for seed in seeds.clone() {
                let base = EnvConfig::new(task, 500 + seed);
                let perturbed = base.clone().with_perturbation(Perturbation::new(kind, 1.0));
                let (clean_env, env) = (
                    Env::new(base).unwrap(),
                    Env::new(perturbed.clone()).unwrap(),
                );
                if kind == PerturbationKind::Language {
                    assert_ne!(clean_env.instruction(), env.instruction(), "{task}/{kind}");
                    assert_eq!(
                        clean_env.render(),
                        env.render(),
                        "{task}/{kind}: pixels changed"
                    );
                } else {
                    assert_eq!(clean_env.instruction(), env.instruction(), "{task}/{kind}");
                    assert_ne!(
                        clean_env.render(),
                        env.render(),
                        "{task}/{kind}: same pixels"
                    );
                }
                solved += rollout(&perturbed, false).0 as usize;
            }
            assert!(
                solved >= 5,
                "{task}/{kind}: expert solved only {solved} of 6"
            );
        }
    }
}

#[test]
fn bad_inputs_are_refused_with_clear_errors() {
    let err = Env::new(EnvConfig::new(Task::Reach, 0).with_image_size(8))
        .err()
        .unwrap();
    assert!(err.to_string().contains("image size 8"), "{err}");
    let bad = EnvConfig::new(Task::Reach, 0)
        .with_perturbation(Perturbation::new(PerturbationKind::Noise, f32::NAN));
    assert!(Env::new(bad).is_err());
    let mut env = Env::new(EnvConfig::new(Task::Reach, 0)).unwrap();
    let err = env.step([f32::NAN, 0.0, 0.0]).unwrap_err();
    assert!(err.to_string().contains("non-finite"), "{err}");
}

#[test]
fn conveyor_speed_and_direction_vary_and_the_block_rides_the_belt() {
    let mut speeds = Vec::new();
    for seed in 0..20 {
        let mut env = Env::new(EnvConfig::new(Task::ConveyorPick, seed)).unwrap();
        let speed = env.privileged().belt_speed.unwrap();
        speeds.push(speed);
        let x0 = env.privileged().objects[0].pos[0];
        for _ in 0..10 {
            env.step([0.0, 0.0, -1.0]).unwrap();
        }
        let dx = env.privileged().objects[0].pos[0] - x0;
        // One second of travel at belt speed, within entrainment lag.
        assert!(
            (dx - speed).abs() < 0.02 + 0.1 * speed.abs(),
            "seed {seed}: moved {dx}, belt {speed}"
        );
    }
    assert!(speeds.iter().any(|s| *s > 0.0) && speeds.iter().any(|s| *s < 0.0));
}

/// The environment state agrees with the privileged view and the state vector, per task: the
/// gripper entries equal the state's, the goal is present exactly where the task has one, the
/// instructed object while it is on the table, and the belt speed only on the conveyor.
#[test]
fn environment_state_names_the_scene_in_its_documented_order() {
    use oflow_sim::{ENV_STATE_DIM, ENV_STATE_NAMES};
    assert_eq!(ENV_STATE_NAMES.len(), ENV_STATE_DIM);
    let at = |name: &str| ENV_STATE_NAMES.iter().position(|n| *n == name).unwrap();
    for task in Task::ALL {
        let config = EnvConfig::new(task, 3);
        let mut env = Env::new(config.clone()).unwrap();
        let mut expert = Expert::new(&config);
        let mut held_steps = 0;
        while !env.done() {
            let e = env.environment_state();
            let s = env.state();
            let p = env.privileged();
            assert_eq!(&e[..5], &s[..5], "{task}: gripper entries");
            assert_eq!(e[at("goal_present")], f32::from(p.goal.is_some()));
            if let Some(g) = p.goal {
                assert_eq!([e[at("goal_x")], e[at("goal_y")]], g, "{task}: goal");
            }
            match p.target_object.map(|i| p.objects[i]) {
                Some(o) if !o.removed => {
                    assert_eq!([e[at("object_x")], e[at("object_y")]], o.pos, "{task}");
                    assert_eq!(e[at("object_present")], 1.0);
                }
                _ => assert_eq!(e[at("object_present")], 0.0, "{task}"),
            }
            held_steps += (e[at("holding_object")] == 1.0) as usize;
            assert_eq!(e[at("belt_speed")] != 0.0, task == Task::ConveyorPick);
            let action = expert.act(&env);
            env.step(action).unwrap();
        }
        let expected_goal = task != Task::Handover;
        assert_eq!(
            env.environment_state()[at("goal_present")] == 1.0,
            expected_goal,
            "{task}"
        );
        // Every task but reach and push has the expert hold the instructed object at some point.
        let grasps = matches!(task, Task::PickPlace | Task::ConveyorPick | Task::Handover);
        assert_eq!(held_steps > 0, grasps, "{task}: {held_steps} steps holding");
    }
}

/// An expert episode with injected recovery noise: success, executed and recorded actions.
fn injected_rollout(
    config: &EnvConfig,
    injection: oflow_sim::Injection,
) -> (bool, Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut env = Env::new(config.clone()).unwrap();
    let mut expert = Expert::new(config).with_injection(injection);
    let (mut executed, mut labels) = (Vec::new(), Vec::new());
    while !env.done() {
        let (run, label) = expert.act_and_label(&env);
        executed.push(run);
        labels.push(label);
        env.step(run).unwrap();
    }
    (env.success(), executed, labels)
}

#[test]
fn injected_noise_changes_what_is_executed_not_what_is_recorded() {
    use oflow_sim::Injection;
    let none = Injection::default();
    let dart = Injection {
        motion_std: 0.3,
        grip_slip: 0.1,
    };
    let mut slips = 0;
    for task in Task::ALL {
        let config = EnvConfig::new(task, 21);
        // Without injection: exactly the plain expert, label = executed.
        let (ok, executed, labels) = injected_rollout(&config, none);
        let plain = rollout(&config, false);
        assert_eq!((ok, &executed), (plain.0, &plain.3), "{task}");
        assert_eq!(executed, labels, "{task}");
        // With it: executed actions deviate from the recorded ones, which stay in range.
        let (_, executed, labels) = injected_rollout(&config, dart);
        let moved = executed
            .iter()
            .zip(&labels)
            .filter(|(e, l)| (e[0] - l[0]).abs() + (e[1] - l[1]).abs() > 1e-6)
            .count();
        assert!(
            moved * 2 > executed.len(),
            "{task}: {moved} of {} noised",
            executed.len()
        );
        assert!(labels.iter().flatten().all(|v| (-1.0..=1.0).contains(v)));
        slips += executed
            .iter()
            .zip(&labels)
            .filter(|(e, l)| e[2] > 0.0 && l[2] < 0.0)
            .count();
        // Deterministic per seed.
        assert_eq!(injected_rollout(&config, dart).1, executed, "{task}");
    }
    assert!(slips > 0, "no premature close was injected in any task");
    // The experts recover from it: most noisy episodes still succeed.
    for task in Task::ALL {
        let solved = (0..20)
            .filter(|&s| injected_rollout(&EnvConfig::new(task, 3000 + s), dart).0)
            .count();
        assert!(
            solved >= 12,
            "{task}: the expert solved {solved} of 20 noisy episodes"
        );
    }
}

/// What DAgger records while a policy drives: clean enough that the expert driven by its own
/// labels solves the tasks, and true to the gripper's state when the driver closed it where
/// the expert would not have.
#[test]
fn intended_actions_solve_the_tasks_and_follow_a_premature_close() {
    for task in Task::ALL {
        let solved = (0..10)
            .filter(|&s| {
                let config = EnvConfig::new(task, 3000 + s);
                let mut env = Env::new(config.clone()).unwrap();
                let mut expert = Expert::new(&config);
                while !env.done() {
                    let action = expert.intended(&env);
                    env.step(action).unwrap();
                }
                env.success()
            })
            .count();
        assert!(
            solved >= 9,
            "{task}: its intended actions solved {solved} of 10"
        );
    }
    let distance = |env: &Env| {
        let p = env.privileged();
        let o = p.objects[p.target_object.unwrap()].pos;
        ((o[0] - p.gripper_pos[0]).powi(2) + (o[1] - p.gripper_pos[1]).powi(2)).sqrt()
    };
    for task in [Task::PickPlace, Task::ConveyorPick, Task::Handover] {
        let (mut early_closes, mut early_catches) = (0, 0);
        for seed in 0..24 {
            let config = EnvConfig::new(task, 3100 + seed);
            // A close far from the object is undone.
            let mut env = Env::new(config.clone()).unwrap();
            let mut expert = Expert::new(&config);
            assert!(
                distance(&env) > 0.1,
                "{task} {seed}: starts near the object"
            );
            env.step([0.0, 0.0, 1.0]).unwrap();
            assert_eq!(expert.intended(&env)[2], -1.0, "{task} {seed}: reopen");
            // A close begun within the grasp radius, before the expert would close, is
            // finished: the label keeps closing until the object is held.
            let mut env = Env::new(config.clone()).unwrap();
            let mut expert = Expert::new(&config);
            let mut closed_early = false;
            while !env.done() && env.privileged().held.is_none() {
                let mut action = expert.intended(&env);
                let d = distance(&env);
                if !closed_early && action[2] < 0.0 && d < 0.045 && d > 0.02 {
                    closed_early = true;
                    action[2] = 1.0;
                } else if closed_early {
                    assert_eq!(action[2], 1.0, "{task} {seed}: the close is undone");
                }
                env.step(action).unwrap();
            }
            early_closes += usize::from(closed_early);
            early_catches += usize::from(closed_early && env.privileged().held.is_some());
        }
        eprintln!("{task}: {early_catches} of {early_closes} early closes caught");
        assert!(
            early_closes >= 4 && early_catches * 4 >= early_closes * 3,
            "{task}: {early_catches} of {early_closes} early closes caught"
        );
    }
}

#[test]
fn target_mask_covers_the_named_object_and_loses_what_the_gripper_hides() {
    let size = 112u32;
    for task in Task::ALL {
        let config = EnvConfig::new(task, 5).with_image_size(size);
        let mut env = Env::new(config.clone()).unwrap();
        let mut expert = Expert::new(&config);
        let p = env.privileged();
        let (target, area) = match p.target_object {
            // Blocks are 0.07 m squares, balls 0.03 m in radius (1 m = `size` px).
            Some(i) if task == Task::Handover => {
                (p.objects[i].pos, std::f32::consts::PI * 3.36f32.powi(2))
            }
            Some(i) => (p.objects[i].pos, 7.84f32.powi(2)),
            // reach: the named marker, 0.03 m in radius.
            None => (p.goal.unwrap(), std::f32::consts::PI * 3.36f32.powi(2)),
        };
        let mask = env.target_mask();
        assert_eq!(mask.len(), (size * size) as usize);
        let on: Vec<(f32, f32)> = (0..mask.len())
            .filter(|&i| mask[i])
            .map(|i| {
                (
                    (i as u32 % size) as f32 + 0.5,
                    (i as u32 / size) as f32 + 0.5,
                )
            })
            .collect();
        let n = on.len() as f32;
        assert!(
            (n - area).abs() < 0.35 * area,
            "{task}: {n} mask pixels, expected about {area:.0}"
        );
        // The mask sits where the object is (image y grows downward).
        let cx = on.iter().map(|p| p.0).sum::<f32>() / n;
        let cy = on.iter().map(|p| p.1).sum::<f32>() / n;
        let (ex, ey) = (target[0] * size as f32, (1.0 - target[1]) * size as f32);
        assert!(
            (cx - ex).abs() < 1.5 && (cy - ey).abs() < 1.5,
            "{task}: mask centered at ({cx:.1}, {cy:.1}), the target at ({ex:.1}, {ey:.1})"
        );
        // Once held, the gripper's fingers cover part of it.
        let mut held = None;
        while !env.done() && held.is_none() {
            let action = expert.act(&env);
            env.step(action).unwrap();
            if env.privileged().held.is_some() {
                held = Some(env.target_mask().iter().filter(|&&m| m).count());
            }
        }
        if let Some(visible) = held {
            assert!(
                (visible as f32) < 0.9 * n,
                "{task}: {visible} pixels visible in the gripper, {n} before"
            );
        }
    }
}

/// The milestones tell the failures apart: the expert holds what the grasping tasks name
/// (and stills the handover ball for the predicate's five steps) and brings the measured
/// point within its goal; a robot that never moves holds nothing, comes no closer than it
/// started, and on the belt loses the block off the belt's end.
#[test]
fn milestones_record_what_an_episode_reached() {
    let mut lost = [0usize; Task::ALL.len()];
    for task in Task::ALL {
        for seed in 0..3 {
            let config = EnvConfig::new(task, seed);
            let mut env = Env::new(config.clone()).unwrap();
            let mut expert = Expert::new(&config);
            while !env.done() {
                let action = expert.act(&env);
                env.step(action).unwrap();
            }
            assert!(env.success(), "{task} seed {seed}: the expert failed");
            let m = env.milestones();
            let grasps = matches!(task, Task::PickPlace | Task::ConveyorPick | Task::Handover);
            assert_eq!(m.target_held, grasps, "{task} seed {seed}: {m:?}");
            assert!(!m.target_lost, "{task} seed {seed}: {m:?}");
            if grasps {
                // The grasp that held it closed within the grasp radius.
                assert!(m.grasp_attempts >= 1, "{task}: {m:?}");
                assert!(m.closest_grasp.unwrap() <= 0.045, "{task}: {m:?}");
            }
            if task == Task::Handover {
                assert!(m.longest_still_hold >= 5, "{m:?}");
                assert_eq!((m.closest_to_goal, m.start_to_goal), (None, None));
            } else {
                assert_eq!(m.longest_still_hold, 0, "{task}: {m:?}");
                // Inside the marker's radius, or inside the zone or bin (half-width 0.1 m at
                // most, so within its diagonal).
                let d = m.closest_to_goal.unwrap();
                let limit = if task == Task::Reach {
                    0.04
                } else {
                    0.1 * 2f32.sqrt()
                };
                assert!(d < limit, "{task} seed {seed}: closest {d} m");
            }

            let mut idle = Env::new(config).unwrap();
            let p = idle.privileged();
            let start = match task {
                Task::Reach => Some(p.gripper_pos),
                _ => p.target_object.map(|i| p.objects[i].pos),
            };
            while !idle.done() {
                idle.step([0.0, 0.0, -1.0]).unwrap();
            }
            let m = idle.milestones();
            assert!(!m.target_held && m.longest_still_hold == 0, "{task}: {m:?}");
            assert_eq!(
                (m.grasp_attempts, m.closest_grasp),
                (0, None),
                "{task}: {m:?}"
            );
            let end = idle.privileged();
            let removed = end.target_object.is_some_and(|i| end.objects[i].removed);
            assert_eq!(m.target_lost, removed, "{task} seed {seed}: {m:?}");
            lost[task as usize] += usize::from(m.target_lost);
            if let (Some(start), Some(goal), Some(closest)) = (start, p.goal, m.closest_to_goal) {
                let d0 = ((start[0] - goal[0]).powi(2) + (start[1] - goal[1]).powi(2)).sqrt();
                assert!(
                    (m.start_to_goal.unwrap() - d0).abs() < 1e-6,
                    "{task}: {m:?}"
                );
                // Nothing pushes a still object, so it comes no closer than it started, to
                // the physics' resting jitter (the belt carries its block either way).
                if task != Task::ConveyorPick {
                    assert!(
                        (closest - d0).abs() < 1e-3,
                        "{task}: closest {closest}, start {d0}"
                    );
                }
            } else {
                assert!(matches!(task, Task::Handover), "{task}: {m:?}");
            }
        }
    }
    // Closing at once, with the ball still at the table's edge, is one attempt that misses
    // by the ball's distance.
    let mut env = Env::new(EnvConfig::new(Task::Handover, 0)).unwrap();
    let p = env.privileged();
    let ball = p.objects[p.target_object.unwrap()].pos;
    let d0 = ((ball[0] - p.gripper_pos[0]).powi(2) + (ball[1] - p.gripper_pos[1]).powi(2)).sqrt();
    for _ in 0..4 {
        env.step([0.0, 0.0, 1.0]).unwrap();
    }
    let m = env.milestones();
    assert_eq!(m.grasp_attempts, 1, "{m:?}");
    let missed_by = m.closest_grasp.unwrap();
    // The ball rolls toward the gripper for one step before the opening crosses.
    assert!(
        missed_by > 0.045 && missed_by < d0,
        "missed by {missed_by}, started {d0} away"
    );
    assert!(!m.target_held);

    // Only the belt carries a still block off the table.
    let conveyor = Task::ConveyorPick as usize;
    assert!(lost[conveyor] > 0, "{lost:?}");
    assert_eq!(lost.iter().sum::<usize>(), lost[conveyor], "{lost:?}");
}

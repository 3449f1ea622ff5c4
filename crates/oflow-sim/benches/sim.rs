//! Simulator throughput: physics steps/s without rendering and rendered frames/s.
//! Run with `cargo xtask bench sim` (release build, one thread).

use std::time::Instant;

use oflow_sim::{Env, EnvConfig, Expert, Task};

fn main() {
    let episodes_per_task = 200;
    println!("| task | expert success (200 seeds) | steps/s (no render) | frames/s (112x112) |");
    println!("|---|---|---|---|");
    let (mut all_steps, mut all_step_secs, mut all_frames, mut all_render_secs) =
        (0u64, 0.0, 0u64, 0.0);
    for task in Task::ALL {
        let mut successes = 0;
        let mut steps = 0u64;
        let start = Instant::now();
        for seed in 0..episodes_per_task {
            let config = EnvConfig::new(task, seed);
            let mut env = Env::new(config.clone()).unwrap();
            let mut expert = Expert::new(&config);
            while !env.done() {
                let action = expert.act(&env);
                env.step(action).unwrap();
                steps += 1;
            }
            successes += env.success() as u32;
        }
        let step_secs = start.elapsed().as_secs_f64();

        // Rendering alone, over the states of a few episodes.
        let mut frames = 0u64;
        let mut render_secs = 0.0;
        for seed in 0..20 {
            let config = EnvConfig::new(task, seed);
            let mut env = Env::new(config.clone()).unwrap();
            let mut expert = Expert::new(&config);
            while !env.done() {
                let t = Instant::now();
                let image = env.render();
                render_secs += t.elapsed().as_secs_f64();
                std::hint::black_box(image);
                frames += 1;
                let action = expert.act(&env);
                env.step(action).unwrap();
            }
        }
        println!(
            "| {task} | {:.1} % | {:.0} | {:.0} |",
            100.0 * successes as f64 / episodes_per_task as f64,
            steps as f64 / step_secs,
            frames as f64 / render_secs
        );
        all_steps += steps;
        all_step_secs += step_secs;
        all_frames += frames;
        all_render_secs += render_secs;
    }
    println!(
        "| all | | {:.0} | {:.0} |",
        all_steps as f64 / all_step_secs,
        all_frames as f64 / all_render_secs
    );
}

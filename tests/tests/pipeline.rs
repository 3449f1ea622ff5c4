//! The whole OFlow pipeline through the `oflow` binary with the tiny configs (what `cargo
//! xtask smoke` runs): stage I, a `plain` base, the full model fine-tuned from it, closed-loop
//! evaluation with JSON and GIFs, the same on the tiny DINOv2 fixture, and the refusals a user
//! meets when pointing commands at the wrong files.

use std::path::Path;
use std::process::{Command, Output};

use oflow_tests::oflow_bin;
use serde_json::Value;

fn oflow(args: &[&str]) -> Output {
    Command::new(oflow_bin())
        .args(args)
        .output()
        .expect("run oflow")
}

fn ok(args: &[&str]) -> Output {
    let out = oflow(args);
    assert!(
        out.status.success(),
        "oflow {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn failure(args: &[&str]) -> String {
    let out = oflow(args);
    assert!(!out.status.success(), "oflow {args:?} should fail");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        !stderr.contains("panicked"),
        "oflow {args:?} panicked: {stderr}"
    );
    stderr.lines().last().unwrap_or("").to_string()
}

fn config(name: &str) -> String {
    format!("{}/../configs/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// `oflow sim collect` of one `reach` demonstration into `out`, followed by episodes `driver`
/// drives (the DAgger options' common part).
fn dagger_collect<'a>(out: &'a Path, driver: &'a Path) -> Vec<&'a str> {
    vec![
        "sim",
        "collect",
        "--task",
        "reach",
        "--episodes",
        "1",
        "--out",
        s(out),
        "--dagger-policy",
        s(driver),
    ]
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// Stage I, a plain base and `variant` fine-tuned from it; returns the policy file.
fn pipeline(dir: &Path, stage1: &str, variant: &str) -> std::path::PathBuf {
    pipeline_on(dir, &config(stage1), variant)
}

/// [`pipeline`] with the stage-I config at a full path.
fn pipeline_on(dir: &Path, stage1: &str, variant: &str) -> std::path::PathBuf {
    let fs = dir.join("foresight");
    ok(&["train-foresight", "--config", stage1, "--run-dir", s(&fs)]);
    let foresight = fs.join("foresight.safetensors");
    let policy = config("tiny-policy.toml");
    ok(&[
        "train-policy",
        "--config",
        &policy,
        "--variant",
        "plain",
        "--foresight",
        s(&foresight),
        "--run-dir",
        s(&dir.join("plain")),
    ]);
    let init = dir.join("plain/policy.safetensors");
    ok(&[
        "train-policy",
        "--config",
        &policy,
        "--variant",
        variant,
        "--foresight",
        s(&foresight),
        "--init",
        s(&init),
        "--run-dir",
        s(&dir.join(variant)),
    ]);
    dir.join(variant).join("policy.safetensors")
}

/// The encoder identity a policy file records (`oflow.encoder`).
fn recorded_encoder(policy: &Path) -> Value {
    let bytes = std::fs::read(policy).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let metadata = header.metadata().clone().unwrap();
    serde_json::from_str(&metadata["oflow.encoder"]).unwrap()
}

fn eval(policy: &Path, tasks: &str, episodes: &str, extra: &[&str]) -> Value {
    let mut args = vec![
        "eval",
        "--policy",
        s(policy),
        "--task",
        tasks,
        "--episodes",
        episodes,
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = ok(&args);
    serde_json::from_slice(&out.stdout).expect("eval --json prints JSON")
}

#[test]
fn tiny_pipeline_trains_evaluates_and_refuses_wrong_files() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let policy = pipeline(dir, "tiny.toml", "oflow");
    for run in ["plain", "oflow"] {
        for file in [
            "policy.safetensors",
            "metrics.jsonl",
            "loss.png",
            "config.toml",
            "timing.json",
        ] {
            assert!(dir.join(run).join(file).exists(), "{run}/{file}");
        }
    }
    // --resume of a finished run trains nothing and leaves its files as they were.
    let plain = dir.join("plain");
    let before: Vec<Vec<u8>> = ["policy.safetensors", "timing.json"]
        .iter()
        .map(|f| std::fs::read(plain.join(f)).unwrap())
        .collect();
    let foresight = dir.join("foresight/foresight.safetensors");
    let out = ok(&[
        "train-policy",
        "--config",
        &config("tiny-policy.toml"),
        "--variant",
        "plain",
        "--foresight",
        s(&foresight),
        "--run-dir",
        s(&plain),
        "--resume",
    ]);
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("nothing trained"), "{said}");
    for (f, b) in ["policy.safetensors", "timing.json"].iter().zip(&before) {
        assert_eq!(&std::fs::read(plain.join(f)).unwrap(), b, "{f} changed");
    }
    let gifs = dir.join("gifs");
    let report = eval(
        &policy,
        "reach,conveyor-pick",
        "2",
        &["--gifs", "1", "--gif-dir", s(&gifs), "--exec-horizon", "4"],
    );
    assert_eq!(report["episodes"], 4);
    assert_eq!(report["variant"], "oflow");
    assert_eq!(report["noise_scale"], 1.0);
    // A deterministic sampler: the same episodes give the same outcomes and steps whatever
    // the noise draws, and a negative scale is refused by name.
    let still = eval(&policy, "reach", "2", &["--noise-scale", "0"]);
    assert_eq!(still["noise_scale"], 0.0);
    let again = eval(&policy, "reach", "2", &["--noise-scale", "0"]);
    assert_eq!(still["tasks"], again["tasks"]);
    // One evaluation episode with `extra` arguments, which must be refused.
    let refused = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--policy",
            s(&policy),
            "--task",
            "reach",
            "--episodes",
            "1",
        ];
        args.extend_from_slice(extra);
        failure(&args)
    };
    let e = refused(&["--noise-scale=-1"]);
    assert!(e.contains("noise scale -1"), "{e}");
    for task in ["reach", "conveyor-pick"] {
        let t = &report["tasks"][task];
        let rate = t["success"].as_f64().unwrap();
        let ci = t["ci95"].as_array().unwrap();
        assert!((0.0..=1.0).contains(&rate), "{t}");
        assert!(
            ci[0].as_f64().unwrap() <= rate && rate <= ci[1].as_f64().unwrap(),
            "{t}"
        );
        assert_eq!(t["episodes"], 2);
    }
    let latency = &report["latency"]["per_call_ms"];
    for stage in ["encode", "foresight", "factorize", "vl", "action", "total"] {
        assert!(
            latency[stage].as_f64().unwrap() >= 0.0,
            "{stage}: {latency}"
        );
    }
    let written: Vec<String> = std::fs::read_dir(&gifs)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(written.len(), 2, "{written:?}");
    assert!(written.iter().all(|n| n.ends_with(".gif")));
    // Deterministic: the same evaluation twice gives the same numbers.
    let again = eval(
        &policy,
        "reach,conveyor-pick",
        "2",
        &["--exec-horizon", "4"],
    );
    assert_eq!(report["tasks"], again["tasks"]);
    // Temporal ensembling that weights the newest chunk alone executes what the plain rule
    // does; a coefficient that is not a number is refused by name.
    let newest = eval(
        &policy,
        "reach,conveyor-pick",
        "2",
        &["--exec-horizon", "4", "--ensemble=-200"],
    );
    assert_eq!(newest["ensemble"], -200.0);
    assert_eq!(report["tasks"], newest["tasks"]);
    let e = refused(&["--ensemble", "NaN"]);
    assert!(e.contains("--ensemble NaN"), "{e}");
    // Per-episode seeds and outcomes, for paired comparisons of variants.
    let reach = &report["tasks"]["reach"];
    assert_eq!(reach["seeds"], serde_json::json!([10000, 10001]));
    let wins = reach["outcomes"].as_array().unwrap();
    assert_eq!(
        wins.iter().filter(|w| w.as_bool().unwrap()).count() as u64,
        reach["successes"].as_u64().unwrap()
    );
    // How each episode failed: per-episode milestones beside the outcomes, and counts over
    // the failed episodes that agree with them. A tiny policy may fail every episode, so
    // only the bookkeeping is checked, not what it reached.
    for (name, task) in report["tasks"].as_object().unwrap() {
        let outcomes = task["outcomes"].as_array().unwrap();
        let failed: Vec<usize> = (0..outcomes.len())
            .filter(|&k| !outcomes[k].as_bool().unwrap())
            .collect();
        let f = &task["failures"];
        assert_eq!(
            f["episodes"].as_u64().unwrap() as usize,
            failed.len(),
            "{name}: {f}"
        );
        for key in ["target_held", "target_lost"] {
            let per_episode = task[key].as_array().unwrap();
            assert_eq!(per_episode.len(), outcomes.len(), "{name}: {key}");
            let among_failed = failed
                .iter()
                .filter(|&&k| per_episode[k].as_bool().unwrap())
                .count();
            assert_eq!(
                f[key].as_u64().unwrap() as usize,
                among_failed,
                "{name}: {key}"
            );
        }
        let closest = task["closest_to_goal"].as_array().unwrap();
        let still = task["longest_still_hold"].as_array().unwrap();
        let start = task["start_to_goal"].as_array().unwrap();
        let n = outcomes.len();
        assert_eq!((closest.len(), still.len(), start.len()), (n, n, n));
        // `reach` always measures the gripper against its marker; nothing here holds still.
        if name == "reach" {
            assert!(
                closest.iter().all(|d| d.as_f64().unwrap() >= 0.0),
                "{closest:?}"
            );
            assert!(start.iter().all(|d| d.as_f64().unwrap() > 0.0), "{start:?}");
            assert!(still.iter().all(|s| s.as_u64() == Some(0)), "{still:?}");
        }
    }

    // Open-loop error on the recorded demonstrations.
    let data = dir.join("foresight/data");
    let out = ok(&[
        "open-loop",
        "--policy",
        s(&policy),
        "--dataset",
        s(&data),
        "--stride",
        "4",
        "--json",
    ]);
    let open: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(open["frames"].as_u64().unwrap() > 0, "{open}");
    for key in ["first_action_mse", "chunk_mse"] {
        let v = open[key].as_f64().unwrap();
        assert!(v.is_finite() && v >= 0.0, "{key}: {open}");
    }
    // With every frame shown another episode's image a camera policy's actions change.
    let open_loop = |policy: &Path, swap: bool| -> Value {
        let mut args = vec![
            "open-loop",
            "--policy",
            s(policy),
            "--dataset",
            s(&data),
            "--stride",
            "4",
            "--json",
        ];
        if swap {
            args.push("--swap-images");
        }
        serde_json::from_slice(&ok(&args).stdout).unwrap()
    };
    let swapped = open_loop(&policy, true);
    assert_eq!(
        swapped["images"],
        "swapped with the next episode of the task"
    );
    assert_eq!(open["images"], "own");
    assert_eq!(swapped["frames"], open["frames"]);
    assert_ne!(swapped["chunk_mse"], open["chunk_mse"], "{open} {swapped}");

    // The privileged-state diagnostic trains from the same data and is evaluated on the
    // simulator's environment state.
    let privileged = dir.join("privileged");
    ok(&[
        "train-policy",
        "--config",
        &config("tiny-policy.toml"),
        "--variant",
        "plain",
        "--observation",
        "environment-state",
        "--foresight",
        s(&dir.join("foresight/foresight.safetensors")),
        "--run-dir",
        s(&privileged),
    ]);
    let report = eval(&privileged.join("policy.safetensors"), "reach", "1", &[]);
    assert_eq!(report["observation"], "environment-state");
    // Its image tokens are masked: swapping the images changes nothing, to the last bit.
    let own = open_loop(&privileged.join("policy.safetensors"), false);
    let swapped = open_loop(&privileged.join("policy.safetensors"), true);
    assert_eq!(own["tasks"], swapped["tasks"]);

    // DAgger: the tiny policy drives `reach` after one demonstration, and the expert labels
    // every frame it visits.
    let collect_driven = |out: &Path, mix: &str, seed: &str, extra: &[&str]| {
        let mut args = dagger_collect(out, &policy);
        args.extend_from_slice(&[
            "--dagger-episodes",
            "2",
            "--dagger-seed",
            seed,
            "--dagger-expert-mix",
            mix,
            "--json",
        ]);
        args.extend_from_slice(extra);
        let out = ok(&args);
        let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
        let recorded = summary["policy_driven_recorded"].as_u64().unwrap() as usize;
        assert_eq!(
            (&summary["episodes"], &summary["policy_driven"]),
            (&Value::from(1 + recorded), &Value::from(2)),
            "{summary}"
        );
        let meta: Value = serde_json::from_slice(
            &std::fs::read(summary["out"].as_str().unwrap().to_owned() + "/meta/oflow_sim.json")
                .unwrap(),
        )
        .unwrap();
        assert_eq!(
            meta["dagger"]["policy_sha256"],
            oflow_core::artifact::sha256_file(&policy).unwrap()
        );
        let drivers: Vec<&Value> = meta["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| &e["driver"])
            .collect();
        assert_eq!(drivers[0], &Value::Null);
        assert!(drivers[1..].iter().all(|d| *d == "policy"), "{drivers:?}");
        let takeover_steps: Vec<Option<usize>> = meta["episodes"].as_array().unwrap()[1..]
            .iter()
            .map(|e| e["takeover_step"].as_u64().map(|t| t as usize))
            .collect();
        let dataset =
            oflow_data::LeRobotDataset::open(Path::new(summary["out"].as_str().unwrap())).unwrap();
        let episodes = (1..1 + recorded)
            .map(|i| {
                let e = dataset.read_episode(i).unwrap();
                let column = |k: &str| e.vector(k).unwrap().data.clone();
                (column("observation.state"), column("action"))
            })
            .collect::<Vec<_>>();
        (episodes, takeover_steps, meta)
    };
    // With the expert's action executed at every step, a driven episode is the expert's clean
    // run, recorded with its intended actions.
    let (expert_driven, steps, _) = collect_driven(&dir.join("dagger-expert"), "1", "40", &[]);
    assert_eq!(steps, [None, None]);
    let episode = oflow_sim::EnvConfig::new(oflow_sim::Task::Reach, 40);
    let (mut env, mut expert) = (
        oflow_sim::Env::new(episode.clone()).unwrap(),
        oflow_sim::Expert::new(&episode),
    );
    let (mut states, mut actions) = (Vec::new(), Vec::new());
    while !env.done() {
        states.extend(env.state());
        let action = expert.intended(&env);
        actions.extend(action);
        env.step(action).unwrap();
    }
    assert_eq!(expert_driven[0], (states, actions));
    // With a takeover, only the part from the takeover step on is recorded: of the expert's
    // own run, its tail, bit for bit. Seed 41's expert takes over at step 7; seed 42's at
    // step 49 of `reach`'s 50, after its episode ended, so it records nothing.
    let (taken_over, steps, meta) = collect_driven(
        &dir.join("dagger-takeover"),
        "1",
        "41",
        &["--dagger-takeover"],
    );
    assert_eq!(steps, [Some(7)]);
    let (states, actions) = &expert_driven[1];
    assert_eq!(
        taken_over[0],
        (
            states[7 * oflow_sim::STATE_DIM..].to_vec(),
            actions[7 * 3..].to_vec()
        )
    );
    let untaken = &meta["dagger"]["not_recorded"];
    assert_eq!(
        (&untaken[0]["seed"], &untaken[0]["takeover_step"]),
        (&Value::from(42), &Value::from(49)),
        "{untaken}"
    );
    // The policy driving visits other states, and those are labeled too.
    let (policy_driven, _, _) = collect_driven(&dir.join("dagger-policy"), "0", "40", &[]);
    // Only the solved ones, when asked: the rest are listed, not recorded.
    let (solved, _, meta) = collect_driven(
        &dir.join("dagger-solved"),
        "0",
        "40",
        &["--dagger-solved-only"],
    );
    let unsolved = meta["dagger"]["not_recorded"].as_array().unwrap();
    assert_eq!(solved.len() + unsolved.len(), 2);
    assert!(
        unsolved.iter().all(|e| e["success"] == false),
        "{unsolved:?}"
    );
    let solved_count: u64 = meta["dagger"]["successes"]["reach"].as_u64().unwrap();
    assert_eq!(solved.len() as u64, solved_count);
    assert_ne!(policy_driven[0].0, expert_driven[0].0);
    assert!(
        policy_driven
            .iter()
            .all(|(states, actions)| states.len() / oflow_sim::STATE_DIM == actions.len() / 3)
    );
    let bad = dir.join("dagger-bad");
    let refused = |driver: &Path, extra: &[&str]| {
        let mut args = dagger_collect(&bad, driver);
        args.extend_from_slice(extra);
        failure(&args)
    };
    let e = refused(&policy, &["--dagger-expert-mix", "1.5"]);
    assert!(e.contains("--dagger-expert-mix 1.5"), "{e}");
    let e = refused(&dir.join("foresight/foresight.safetensors"), &[]);
    assert!(e.contains("expected 'policy'"), "{e}");
    assert!(!bad.exists());
    let e = failure(&[
        "train-policy",
        "--config",
        &config("tiny-policy.toml"),
        "--observation",
        "x-ray",
        "--foresight",
        s(&dir.join("foresight/foresight.safetensors")),
        "--run-dir",
        s(&dir.join("bad-observation")),
    ]);
    assert!(e.contains("--observation x-ray"), "{e}");

    let foresight = dir.join("foresight/foresight.safetensors");
    let e = failure(&["eval", "--policy", s(&foresight), "--task", "reach"]);
    assert!(e.contains("is 'foresight', expected 'policy'"), "{e}");
    let e = failure(&[
        "eval",
        "--policy",
        s(&policy),
        "--task",
        "reach",
        "--exec-horizon",
        "17",
    ]);
    assert!(e.contains("exceeds the policy's chunk of 16"), "{e}");
    let e = failure(&["eval", "--policy", s(&policy), "--task", "fly"]);
    assert!(e.contains("unknown task 'fly'"), "{e}");
    let e = failure(&[
        "train-policy",
        "--config",
        &config("tiny-policy.toml"),
        "--foresight",
        s(&foresight),
        "--run-dir",
        s(&dir.join("oflow")),
    ]);
    assert!(e.contains("already holds a run"), "{e}");
    let e = failure(&[
        "train-policy",
        "--config",
        &config("tiny-policy.toml"),
        "--foresight",
        s(&foresight),
        "--init",
        s(&foresight),
        "--run-dir",
        s(&dir.join("bad-init")),
    ]);
    assert!(e.contains("expected 'policy'"), "{e}");
    let e = failure(&[
        "train-policy",
        "--config",
        &config("tiny-policy.toml"),
        "--foresight",
        s(&policy),
        "--run-dir",
        s(&dir.join("bad-foresight")),
    ]);
    assert!(e.contains("policy.safetensors"), "{e}");
    let e = failure(&["train-policy", "--config", &config("tiny-policy.toml")]);
    assert!(e.contains("no foresight checkpoint"), "{e}");

    // The rollouts precomputed once (what the demo shares between oflow and no-oa) train the
    // policy the fine-tune above trained, byte for byte; another variant's run refuses them.
    let rollouts = dir.join("rollouts.safetensors");
    let owned = |args: &[&str]| args.iter().map(|a| a.to_string()).collect::<Vec<String>>();
    let policy_config = config("tiny-policy.toml");
    let rollout_args = |variant: &str, threads: &str| {
        owned(&[
            "precompute-rollouts",
            "--config",
            &policy_config,
            "--variant",
            variant,
            "--threads",
            threads,
            "--foresight",
            s(&foresight),
            "--out",
            s(&rollouts),
        ])
    };
    fn borrowed(args: &[String]) -> Vec<&str> {
        args.iter().map(String::as_str).collect()
    }
    ok(&borrowed(&rollout_args("oflow", "2")));
    let init = dir.join("plain/policy.safetensors");
    let finetune = |run: &str, variant: &str| {
        owned(&[
            "train-policy",
            "--config",
            &policy_config,
            "--variant",
            variant,
            "--foresight",
            s(&foresight),
            "--init",
            s(&init),
            "--rollouts",
            s(&rollouts),
            "--run-dir",
            s(&dir.join(run)),
        ])
    };
    ok(&borrowed(&finetune("oflow-shared", "oflow")));
    assert!(
        std::fs::read(dir.join("oflow-shared/policy.safetensors")).unwrap()
            == std::fs::read(&policy).unwrap(),
        "oflow trained on the precomputed rollouts differs from its own precomputation"
    );
    let e = failure(&borrowed(&finetune("no-foresight-shared", "no-foresight")));
    assert!(
        e.contains("variant 'no-foresight' reads no foresight rollout"),
        "{e}"
    );
    let e = failure(&borrowed(&rollout_args("plain", "1")));
    assert!(
        e.contains("variant 'plain' reads no foresight rollout"),
        "{e}"
    );
    let e = failure(&borrowed(&rollout_args("oflow", "0")));
    assert!(e.contains("--threads 0"), "{e}");
}

#[test]
fn tiny_pipeline_runs_on_the_dinov2_fixture() {
    let tmp = tempfile::tempdir().unwrap();
    let policy = pipeline(tmp.path(), "tiny-dinov2.toml", "no-oa");
    let report = eval(&policy, "reach", "1", &[]);
    assert_eq!(report["episodes"], 1);
    assert_eq!(report["variant"], "no-oa");
    let encoder = recorded_encoder(&policy);
    assert_eq!(encoder["kind"], "dinov2");
    assert!(
        encoder["weights_sha256"]
            .as_str()
            .is_some_and(|h| h.len() == 64)
    );
}

#[test]
fn tiny_pipeline_runs_on_a_stage0_encoder_and_writes_the_same_bytes_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let stage0 = tmp.path().join("encoder");
    let run = tmp.path().join("run");
    let args = [
        "train-encoder",
        "--config",
        &config("tiny-encoder.toml"),
        "--run-dir",
        s(&stage0),
    ];
    let stage1_path = tmp.path().join("stage1.toml");
    // Stage 0, then stage I and II on the trained folder, through the same [encoder] table a
    // user writes.
    let all_stages = || {
        ok(&args);
        let stage1 = std::fs::read_to_string(config("tiny-dinov2.toml"))
            .unwrap()
            .replace(
                "sim = { tasks = [\"reach\", \"conveyor-pick\"], episodes = 3, seed = 0, image_size = 112 }",
                &format!("dataset = {:?}", s(&stage0.join("data"))),
            )
            .replace(
                "weights = \"../tests/fixtures/dinov2/registers-tiny\"",
                &format!("weights = {:?}", s(&stage0.join("encoder"))),
            );
        assert!(stage1.contains("dataset =") && stage1.contains("/encoder\""));
        std::fs::write(&stage1_path, stage1).unwrap();
        pipeline_on(&run, s(&stage1_path), "oflow")
    };
    let policy = all_stages();
    for file in [
        "encoder/config.json",
        "encoder/model.safetensors",
        "encoder.toml",
        "metrics.jsonl",
        "loss.png",
        "config.toml",
    ] {
        assert!(stage0.join(file).is_file(), "{file} missing");
    }
    assert_eq!(
        std::fs::read_to_string(stage0.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count(),
        4
    );
    let e = failure(&args);
    assert!(e.contains("--resume"), "{e}");
    let report = eval(&policy, "reach", "1", &[]);
    assert_eq!(report["episodes"], 1);
    let encoder = recorded_encoder(&policy);
    assert_eq!(encoder["kind"], "dinov2");

    // The same commands at the same paths again write the same bytes: the simulator's
    // dataset, the encoder folder, the latent cache, checkpoints, policies, optimizer states
    // and figures. Only wall-clock measurements may differ (timing.json, metrics' `*_per_s`).
    let first = tmp.path().join("first");
    std::fs::create_dir(&first).unwrap();
    std::fs::rename(&stage0, first.join("encoder")).unwrap();
    std::fs::rename(&run, first.join("run")).unwrap();
    all_stages();
    let mut compared = 0;
    for (again, before) in [(&stage0, first.join("encoder")), (&run, first.join("run"))] {
        compared += same_tree(again, &before);
    }
    assert!(compared >= 40, "only {compared} files compared");
}

/// Assert that `a` and `b` hold the same files with the same bytes, apart from wall-clock
/// measurements; returns the number of files compared.
fn same_tree(a: &Path, b: &Path) -> usize {
    let list = |root: &Path| {
        let mut files = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    stack.push(path);
                } else {
                    files.push(path.strip_prefix(root).unwrap().to_path_buf());
                }
            }
        }
        files.sort();
        files
    };
    let files = list(a);
    assert_eq!(
        files,
        list(b),
        "{} and {}: different files",
        a.display(),
        b.display()
    );
    for file in &files {
        let (x, y) = (
            std::fs::read(a.join(file)).unwrap(),
            std::fs::read(b.join(file)).unwrap(),
        );
        match file.file_name().and_then(|n| n.to_str()) {
            Some("timing.json") => {}
            Some("metrics.jsonl") => assert_eq!(
                without_wall_clock(&x),
                without_wall_clock(&y),
                "{}: metrics differ beyond wall-clock fields",
                a.join(file).display()
            ),
            _ => assert!(
                x == y,
                "{}: the second run wrote other bytes",
                a.join(file).display()
            ),
        }
    }
    files.len()
}

/// `metrics.jsonl` rows without their throughput fields (`*_per_s`).
fn without_wall_clock(bytes: &[u8]) -> Vec<Value> {
    std::str::from_utf8(bytes)
        .unwrap()
        .lines()
        .map(|line| {
            let mut row: Value = serde_json::from_str(line).unwrap();
            row.as_object_mut()
                .unwrap()
                .retain(|k, _| !k.ends_with("_per_s"));
            row
        })
        .collect()
}

/// Run `args` (plus `--resume` once the run folder holds a checkpoint) and SIGKILL it after
/// each of `delays`, restarting until a start finishes. Returns how many starts were killed.
/// Where a kill lands depends on the machine's speed; the assertions after it hold wherever
/// it lands.
fn run_with_kills(args: &[&str], run: &Path, delays_ms: &[u64]) -> usize {
    let mut killed = 0;
    for delay in delays_ms.iter().map(|d| Some(*d)).chain([None]) {
        let mut full: Vec<&str> = args.to_vec();
        if run.join("trainer_state.json").exists() {
            full.push("--resume");
        }
        let mut child = Command::new(oflow_bin())
            .args(&full)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("start oflow");
        if let Some(delay) = delay {
            std::thread::sleep(std::time::Duration::from_millis(delay));
            if child.try_wait().unwrap().is_none() {
                child.kill().unwrap(); // SIGKILL on Unix
                child.wait().unwrap();
                killed += 1;
                continue;
            }
        }
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "oflow {full:?} after {killed} kills: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        return killed;
    }
    unreachable!("the last start runs to the end")
}

#[test]
fn trainers_killed_at_any_point_resume_to_the_uninterrupted_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    // The tiny configs with a checkpoint every few steps, so kills land between, before and
    // during checkpoint writes.
    let edited = |name: &str, from: &str, to: &str| {
        let text = std::fs::read_to_string(config(name)).unwrap();
        assert!(text.contains(from), "{name} has no {from}");
        let path = dir.join(name);
        std::fs::write(&path, text.replace(from, to)).unwrap();
        path
    };
    let stage1 = edited("tiny.toml", "checkpoint_every = 40", "checkpoint_every = 3");
    let stage2 = edited(
        "tiny-policy.toml",
        "checkpoint_every = 10",
        "checkpoint_every = 2",
    );
    let foresight_run = dir.join("foresight");
    let policy_run = dir.join("policy");
    let foresight = foresight_run.join("foresight.safetensors");
    let stage1_args = [
        "train-foresight",
        "--config",
        s(&stage1),
        "--run-dir",
        s(&foresight_run),
    ];
    let stage2_args = [
        "train-policy",
        "--config",
        s(&stage2),
        "--variant",
        "oflow",
        "--foresight",
        s(&foresight),
        "--run-dir",
        s(&policy_run),
    ];
    // Uninterrupted, then moved aside; then the same commands at the same paths, killed.
    ok(&stage1_args);
    ok(&stage2_args);
    let first = dir.join("first");
    std::fs::create_dir(&first).unwrap();
    std::fs::rename(&foresight_run, first.join("foresight")).unwrap();
    std::fs::rename(&policy_run, first.join("policy")).unwrap();
    // --resume without a checkpoint keeps its clear error and leaves nothing behind.
    let err = failure(&[&stage1_args[..], &["--resume"]].concat());
    assert!(err.contains("nothing to resume"), "{err}");
    let delays: Vec<u64> = (0..12).map(|i| 60 + 90 * i).collect();
    assert!(!foresight_run.join("trainer_state.json").exists());
    // What a kill mid-write leaves, planted so that the sweep is tested wherever kills land:
    // a temporary file and a staging folder of another process.
    for run in [&foresight_run, &policy_run] {
        std::fs::create_dir_all(run.join(".latents.staging-1-2")).unwrap();
        std::fs::write(run.join(".latents.staging-1-2/x"), b"partial").unwrap();
        std::fs::write(run.join(".config.toml.tmp-1-3"), b"partial").unwrap();
    }
    let kills = (
        run_with_kills(&stage1_args, &foresight_run, &delays),
        run_with_kills(&stage2_args, &policy_run, &delays),
    );
    eprintln!(
        "killed stage I {} times, stage II {} times",
        kills.0, kills.1
    );
    same_tree(&foresight_run, &first.join("foresight"));
    same_tree(&policy_run, &first.join("policy"));
    // A kill after the last checkpoint but before the plot and timing were written: resuming
    // the finished run trains nothing, redraws the same plot and says the timing was lost.
    let plot = std::fs::read(policy_run.join("loss.png")).unwrap();
    let timing = std::fs::read(policy_run.join("timing.json")).unwrap();
    for lost in ["loss.png", "timing.json"] {
        std::fs::remove_file(policy_run.join(lost)).unwrap();
    }
    ok(&[&stage2_args[..], &["--resume"]].concat());
    assert_eq!(std::fs::read(policy_run.join("loss.png")).unwrap(), plot);
    let redone = std::fs::read_to_string(policy_run.join("timing.json")).unwrap();
    assert!(
        redone.contains("killed after its last checkpoint"),
        "{redone}"
    );
    // With its timing in place, a resumed finished run leaves it alone.
    std::fs::write(policy_run.join("timing.json"), &timing).unwrap();
    ok(&[&stage2_args[..], &["--resume"]].concat());
    assert_eq!(
        std::fs::read(policy_run.join("timing.json")).unwrap(),
        timing
    );
}

/// Copy the files of folder `from` into a new folder `to`.
fn copy_folder(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

/// The tensors of a safetensors file, as (name, dtype, shape, bytes).
fn tensors_of(path: &Path) -> Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    file.tensors()
        .into_iter()
        .map(|(name, view)| {
            (
                name,
                view.dtype(),
                view.shape().to_vec(),
                view.data().to_vec(),
            )
        })
        .collect()
}

fn write_tensors(path: &Path, tensors: &[(String, safetensors::Dtype, Vec<usize>, Vec<u8>)]) {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

/// A policy whose ψ is GR00T N1.5's backbone (the tiny sharded bf16 fixture in the published
/// layout) trains with the features computed once per frame, records the backbone's files by
/// SHA-256, evaluates closed loop and serves; a changed shard is refused by name, and
/// `--backbone-checkpoint` points a policy at a moved folder. `--init` takes a GR00T checkpoint
/// folder's action head (the published-names fixture, sharded here).
#[test]
fn a_policy_on_groots_backbone_trains_evaluates_and_serves() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let fs = dir.join("foresight");
    ok(&[
        "train-foresight",
        "--config",
        &config("tiny.toml"),
        "--run-dir",
        s(&fs),
    ]);
    let foresight = fs.join("foresight.safetensors");
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/eagle-processor/tiny-28");
    let (groot, eagle) = (dir.join("groot"), dir.join("eagle"));
    copy_folder(&fixture.join("groot"), &groot);
    copy_folder(&fixture.join("eagle"), &eagle);

    let mut policy_config: toml::Table =
        toml::from_str(&std::fs::read_to_string(config("tiny-policy.toml")).unwrap()).unwrap();
    let policy_table = policy_config["policy"].as_table_mut().unwrap();
    policy_table.insert(
        "backbone".into(),
        toml::Value::Table(toml::Table::from_iter([
            ("checkpoint".to_string(), toml::Value::from(s(&groot))),
            ("eagle".to_string(), toml::Value::from(s(&eagle))),
        ])),
    );
    // The fixture's eagle_linear projects to 20 (backbone_cfg.project_to_dim); the head's
    // VL self-attention splits that width into its heads.
    let head_table = policy_table["head"].as_table_mut().unwrap();
    head_table.insert("backbone_embedding_dim".into(), toml::Value::from(20));
    head_table.insert("vl_heads".into(), toml::Value::from(2));
    head_table.insert("vl_head_dim".into(), toml::Value::from(10));
    let groot_config = dir.join("groot-policy.toml");
    std::fs::write(&groot_config, toml::to_string(&policy_config).unwrap()).unwrap();
    let run = dir.join("on-groot");
    let train = |run: &Path| {
        let out = ok(&[
            "train-policy",
            "--config",
            s(&groot_config),
            "--foresight",
            s(&foresight),
            "--run-dir",
            s(run),
        ]);
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let log = train(&run);
    let policy = run.join("policy.safetensors");

    // The features are computed once and kept beside the latent cache; a second run reads
    // them and trains the same policy to the byte. A damaged table is refused by name.
    let table = log
        .lines()
        .find_map(|l| {
            l.split_once(") written to ")
                .map(|(_, p)| std::path::PathBuf::from(p.trim()))
        })
        .unwrap_or_else(|| panic!("no feature table written: {log}"));
    let name = table.file_name().unwrap().to_string_lossy().to_string();
    assert!(name.starts_with("backbone-") && table.is_file(), "{log}");
    let again = dir.join("on-groot-again");
    let log = train(&again);
    assert!(
        log.contains(&format!(") read from {}", table.display())),
        "{log}"
    );
    assert_eq!(
        std::fs::read(again.join("policy.safetensors")).unwrap(),
        std::fs::read(&policy).unwrap(),
        "features read back train the same policy"
    );
    let intact = std::fs::read(&table).unwrap();
    std::fs::write(&table, &intact[..intact.len() / 2]).unwrap();
    let e = failure(&[
        "train-policy",
        "--config",
        s(&groot_config),
        "--foresight",
        s(&foresight),
        "--run-dir",
        s(&dir.join("on-a-damaged-table")),
    ]);
    assert!(
        e.contains(&name) && e.contains("delete it to recompute"),
        "{e}"
    );
    std::fs::write(&table, &intact).unwrap();
    let bytes = std::fs::read(&policy).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let recorded: Value =
        serde_json::from_str(&header.metadata().clone().unwrap()["oflow.config"]).unwrap();
    let files = &recorded["policy"]["backbone"]["files"];
    for key in [
        "checkpoint/config.json",
        "checkpoint/model.safetensors.index.json",
        "checkpoint/model-00001-of-00002.safetensors",
        "checkpoint/model-00002-of-00002.safetensors",
        "eagle/config.json",
        "eagle/vocab.json",
    ] {
        assert_eq!(
            files[key].as_str().map(str::len),
            Some(64),
            "{key}: {files}"
        );
    }

    let report = eval(&policy, "reach", "1", &[]);
    assert_eq!(report["episodes"], 1, "{report}");
    assert!(
        report["latency"]["per_call_ms"]["vl"].as_f64().unwrap() > 0.0,
        "{report}"
    );

    // Served: the policy's backbone runs behind the server's backend, and `oflow serve` starts
    // on it and answers its health check.
    let loaded = oflow_policy::Policy::load(
        &policy,
        &oflow_policy::LoadOptions::default(),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    let mut backend = oflow_server::PolicyBackend::new(loaded);
    let spec = oflow_server::Backend::spec(&backend);
    assert!(
        spec.info
            .iter()
            .any(|(k, v)| k == "backbone" && v.contains("groot")),
        "{:?}",
        spec.info
    );
    let observation = oflow_server::Observation {
        width: 112,
        height: 112,
        rgb: vec![90; 112 * 112 * 3],
        state: vec![0.0; spec.state_dim],
        prompt: "reach the red marker".into(),
    };
    let chunks = oflow_server::Backend::infer(&mut backend, &[observation], 0).unwrap();
    assert_eq!(chunks[0].len(), spec.action_horizon * spec.action_dim);
    assert!(chunks[0].iter().all(|v| v.is_finite()));
    let mut server = Command::new(oflow_bin())
        .args(["serve", "--policy", s(&policy), "--port", "0"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(server.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let port = line.trim().rsplit(':').next().unwrap().to_string();
    let health = (|| -> std::io::Result<String> {
        use std::io::{Read, Write};
        let mut stream = std::net::TcpStream::connect(format!("127.0.0.1:{port}"))?;
        stream.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")?;
        let mut answer = String::new();
        stream.read_to_string(&mut answer)?;
        Ok(answer)
    })();
    let _ = server.kill();
    let _ = server.wait();
    let health = health.unwrap();
    assert!(health.starts_with("HTTP/1.1 200"), "{line} {health}");

    // A shard that changed is refused by name, with both hashes; the original folder, given
    // with --backbone-checkpoint, holds the recorded files.
    let shard = groot.join("model-00002-of-00002.safetensors");
    let mut changed = std::fs::read(&shard).unwrap();
    let last = changed.len() - 1;
    changed[last] ^= 1;
    std::fs::write(&shard, &changed).unwrap();
    let e = failure(&[
        "eval",
        "--policy",
        s(&policy),
        "--task",
        "reach",
        "--episodes",
        "1",
    ]);
    assert!(
        e.contains("model-00002-of-00002.safetensors")
            && e.contains(
                files["checkpoint/model-00002-of-00002.safetensors"]
                    .as_str()
                    .unwrap()
            )
            && e.contains("--backbone-checkpoint"),
        "{e}"
    );
    let moved = eval(
        &policy,
        "reach",
        "1",
        &["--backbone-checkpoint", s(&fixture.join("groot"))],
    );
    assert_eq!(moved["episodes"], 1, "{moved}");
    assert_eq!(
        moved["tasks"], report["tasks"],
        "the same files give the same episode"
    );

    // A backbone whose features are not the head's width is refused before training.
    policy_config["policy"]["head"]
        .as_table_mut()
        .unwrap()
        .insert("backbone_embedding_dim".into(), toml::Value::from(32));
    policy_config["policy"]["head"]
        .as_table_mut()
        .unwrap()
        .insert("vl_head_dim".into(), toml::Value::from(16));
    std::fs::write(&groot_config, toml::to_string(&policy_config).unwrap()).unwrap();
    copy_folder(&fixture.join("groot"), &groot);
    let e = failure(&[
        "train-policy",
        "--config",
        s(&groot_config),
        "--foresight",
        s(&foresight),
        "--run-dir",
        s(&dir.join("too-wide")),
    ]);
    assert!(
        e.contains("20 wide") && e.contains("backbone_embedding_dim"),
        "{e}"
    );

    // --init from a GR00T N1.5 checkpoint folder: the published action-head names, in two
    // shards with an index (beside a backbone tensor the head ignores).
    let head_fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/gr00t");
    let published = dir.join("gr00t-n1.5");
    std::fs::create_dir_all(&published).unwrap();
    let mut head: Vec<_> = tensors_of(&head_fixture.join("weights.safetensors"))
        .into_iter()
        .map(|(n, d, sh, b)| (format!("action_head.{n}"), d, sh, b))
        .collect();
    head.sort_by(|a, b| a.0.cmp(&b.0));
    let second = head.split_off(head.len() / 2);
    let mut first = head;
    first.push((
        "backbone.eagle_linear.bias".into(),
        safetensors::Dtype::F32,
        vec![2],
        vec![0; 8],
    ));
    let mut weight_map = serde_json::Map::new();
    for (name, tensors) in [
        ("model-00001-of-00002.safetensors", &first),
        ("model-00002-of-00002.safetensors", &second),
    ] {
        write_tensors(&published.join(name), tensors);
        for t in tensors.iter() {
            weight_map.insert(t.0.clone(), Value::from(name));
        }
    }
    std::fs::write(
        published.join("model.safetensors.index.json"),
        serde_json::json!({"metadata": {}, "weight_map": weight_map}).to_string(),
    )
    .unwrap();
    std::fs::copy(
        head_fixture.join("config.json"),
        published.join("config.json"),
    )
    .unwrap();
    let head_config: Value =
        serde_json::from_str(&std::fs::read_to_string(head_fixture.join("config.json")).unwrap())
            .unwrap();
    let dit = &head_config["diffusion_model_cfg"];
    let vl = &head_config["vl_self_attention_cfg"];
    let init_config = format!(
        "[policy]\nvariant = \"plain\"\nvl = {{ pool = 2, max_words = 16, buckets = 256 }}\n\n\
         [policy.head]\nhidden_size = {}\ninput_embedding_dim = {}\nbackbone_embedding_dim = {}\n\
         max_num_embodiments = {}\nnum_target_vision_tokens = {}\nmax_seq_len = {}\n\
         max_state_dim = {}\naction_dim = {}\ndit_layers = {}\ndit_heads = {}\ndit_head_dim = {}\n\
         vl_layers = {}\nvl_heads = {}\nvl_head_dim = {}\nnum_inference_timesteps = 4\n\n\
         [train]\nsteps = 1\nbatch_size = 4\nlr = 1e-12\nweight_decay = 0.0\nseed = 0\ncheckpoint_every = 1\n",
        head_config["hidden_size"],
        head_config["input_embedding_dim"],
        head_config["backbone_embedding_dim"],
        head_config["max_num_embodiments"],
        head_config["num_target_vision_tokens"],
        head_config["max_seq_len"],
        head_config["max_state_dim"],
        head_config["max_action_dim"],
        dit["num_layers"],
        dit["num_attention_heads"],
        dit["attention_head_dim"],
        vl["num_layers"],
        vl["num_attention_heads"],
        vl["attention_head_dim"],
    );
    let init_toml = dir.join("gr00t-init.toml");
    std::fs::write(&init_toml, init_config).unwrap();
    let from_gr00t = dir.join("from-gr00t");
    ok(&[
        "train-policy",
        "--config",
        s(&init_toml),
        "--foresight",
        s(&foresight),
        "--init",
        s(&published),
        "--run-dir",
        s(&from_gr00t),
    ]);
    let trained = tensors_of(&from_gr00t.join("policy.safetensors"));
    let published_head = tensors_of(&head_fixture.join("weights.safetensors"));
    // (published name, the policy file's name: burn's, where LayerNorm's weight is gamma)
    for (name, stored) in [
        (
            "model.transformer_blocks.0.attn1.to_q.bias",
            "action_head.model.transformer_blocks.0.attn1.to_q.bias",
        ),
        ("vlln.weight", "action_head.vlln.gamma"),
    ] {
        let want = &published_head.iter().find(|t| t.0 == name).unwrap().3;
        let got = &trained
            .iter()
            .find(|t| t.0 == stored)
            .unwrap_or_else(|| panic!("{stored} in the policy"))
            .3;
        let f = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let diff = f(want)
            .iter()
            .zip(f(got))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 1e-6, "{name}: {diff}");
    }
    // A folder whose head does not fit the configured one is refused by tensor.
    let e = failure(&[
        "train-policy",
        "--config",
        &config("tiny-policy.toml"),
        "--variant",
        "plain",
        "--foresight",
        s(&foresight),
        "--init",
        s(&published),
        "--run-dir",
        s(&dir.join("misfit")),
    ]);
    assert!(e.contains("gr00t-n1.5") && e.contains("has shape"), "{e}");
}

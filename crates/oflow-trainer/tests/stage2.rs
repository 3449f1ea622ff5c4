//! Stage II end to end on a tiny dataset: an interrupted and resumed run reproduces the
//! uninterrupted one, a head started from a `plain` policy computes exactly what that policy
//! computed, and policies refuse mismatched checkpoints, bad observations and non-finite
//! actions with errors that name the offending part.

use std::path::Path;

use burn::module::Param;
use burn::tensor::{Device, Distribution, Int, Tensor};
use oflow_action_expert::ActionHeadConfig;
use oflow_data::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord, LeRobotDataset};
use oflow_encoder::{EncoderSpec, ImageEncoder, PixelPatchConfig, RgbRef};
use oflow_factorization::FactorizerConfig;
use oflow_foresight::{ForesightConfig, RolloutConfig};
use oflow_latents::{EncodeOptions, LatentCache, LatentDtype, encode_dataset};
use oflow_nn::noise::{Stream, rng_for};
use oflow_policy::checkpoint;
use oflow_policy::{LoadOptions, Policy, PolicyError, PolicyInput, Variant};
use oflow_trainer::rollouts::write_rollouts;
use oflow_trainer::stage1::{ForesightTrainConfig, RunOptions, TrainSettings};
use oflow_trainer::stage2::{
    Frozen, POLICY_FILE, PolicyData, PolicyRunOptions, PolicyStepReport, PolicyTemplate,
    PolicyTrainConfig, PolicyTrainSettings, load_foresight, train_policy,
};
use oflow_trainer::train_foresight;
use oflow_vl::StandInConfig;

const SIDE: usize = 28;

fn encoder_spec() -> EncoderSpec {
    EncoderSpec::PixelPatch(PixelPatchConfig {
        patch: 14,
        dim: 4,
        seed: 0,
        position_dim: 4,
        position_scale: 1.0,
        cells: 0,
    })
}

/// One observation of `image` (a [`frame`]) with the state `[3, 1]` and the instruction
/// "push".
fn push_input(image: &[u8]) -> PolicyInput<'_> {
    PolicyInput {
        image: RgbRef {
            width: SIDE as u32,
            height: SIDE as u32,
            data: image,
        },
        state: &[3.0, 1.0],
        instruction: "push",
        history: &[],
    }
}

fn frame(f: usize, e: usize) -> Vec<u8> {
    let mut rgb = vec![20u8; SIDE * SIDE * 3];
    let x0 = (f + 3 * e) % 20;
    for y in 8..16 {
        for x in x0..x0 + 8 {
            rgb[(y * SIDE + x) * 3] = 240;
        }
    }
    rgb
}

/// One top camera of SIDE² pixels and the given vector names.
fn dataset_spec(state: &[&str], action: &[&str], environment_state: &[&str]) -> DatasetSpec {
    let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect();
    DatasetSpec {
        fps: 10,
        robot_type: "test".into(),
        cameras: vec![CameraSpec {
            name: "top".into(),
            height: SIDE as u32,
            width: SIDE as u32,
        }],
        state_names: names(state),
        action_names: names(action),
        environment_state_names: names(environment_state),
    }
}

/// A dataset of a square moving right (2 state values, 2 action values), its latent cache,
/// and a foresight checkpoint trained for a few steps on it.
fn setup(dir: &Path, foresight_seed: u64) -> (LeRobotDataset, LatentCache, std::path::PathBuf) {
    setup_episodes(dir, foresight_seed, 3)
}

/// [`setup`] with `episodes` episodes of 12 frames (the first call in `dir` decides).
fn setup_episodes(
    dir: &Path,
    foresight_seed: u64,
    episodes: usize,
) -> (LeRobotDataset, LatentCache, std::path::PathBuf) {
    let spec = dataset_spec(&["x", "v"], &["dx", "grip"], &["x", "v", "square_x"]);
    let data = dir.join("data");
    if !data.exists() {
        let mut writer = DatasetWriter::create(&data, spec, false).unwrap();
        for e in 0..episodes {
            let frames: Vec<FrameRecord> = (0..12)
                .map(|f| FrameRecord {
                    images: vec![frame(f, e)],
                    state: vec![f as f32, 1.0],
                    action: vec![0.5 + 0.1 * e as f32, (f % 2) as f32],
                    environment_state: vec![f as f32, 1.0, ((f + 3 * e) % 20) as f32],
                })
                .collect();
            writer
                .add_episode(
                    if e == 0 {
                        "push the red square"
                    } else {
                        "push"
                    },
                    &frames,
                )
                .unwrap();
        }
        writer.finish().unwrap();
    }
    let device = Device::flex();
    let encoder = ImageEncoder::from_spec(&encoder_spec(), &device).unwrap();
    let out = dir.join("latents");
    let dataset = LeRobotDataset::open(&data).unwrap();
    if !out.exists() {
        let options = EncodeOptions {
            dtype: LatentDtype::F32,
            ..Default::default()
        };
        encode_dataset(&dataset, &encoder, &device, &out, &options, |_| {}).unwrap();
    }
    let cache = LatentCache::open(&out).unwrap();
    let stage1 = ForesightTrainConfig {
        model: ForesightConfig {
            latent_dim: 8,
            grid: [2, 2],
            hidden: 32,
            layers: 1,
            heads: 2,
            mlp_ratio: 2.0,
            rope_axes: [4, 6, 6],
            rope_theta: 100.0,
            freq_dim: 32,
            eps: 1e-6,
        },
        objective: Default::default(),
        rollout: RolloutConfig {
            frames: 2,
            steps: 2,
            kv_cache: true,
        },
        train: TrainSettings {
            steps: 3,
            batch_size: 2,
            tube_frames: 3,
            stride: 2,
            lr: 1e-3,
            weight_decay: 0.0,
            betas: [0.9, 0.999],
            eps: 1e-8,
            warmup_steps: 1,
            decay: Default::default(),
            min_lr_ratio: 0.1,
            grad_clip: Some(1.0),
            accumulation: 1,
            seed: foresight_seed,
            checkpoint_every: 3,
            ema_decay: None,
        },
    };
    let run = dir.join(format!("foresight-{foresight_seed}"));
    if !run.join("foresight.safetensors").exists() {
        train_foresight(
            &stage1,
            serde_json::json!({ "encoder": encoder_spec() }),
            &cache,
            &run,
            &device,
            &RunOptions::default(),
            |_| {},
        )
        .unwrap();
    }
    (dataset, cache, run.join("foresight.safetensors"))
}

fn config(variant: Variant, steps: u64) -> PolicyTrainConfig {
    PolicyTrainConfig {
        policy: PolicyTemplate {
            variant,
            patch_pool: 1,
            head: ActionHeadConfig {
                action_dim: 4,
                action_horizon: 4,
                max_state_dim: 3,
                hidden_size: 16,
                input_embedding_dim: 16,
                backbone_embedding_dim: 12,
                max_num_embodiments: 1,
                num_target_vision_tokens: 2,
                max_seq_len: 8,
                dit_layers: 2,
                dit_heads: 2,
                dit_head_dim: 8,
                vl_layers: 1,
                vl_heads: 2,
                vl_head_dim: 6,
                ..ActionHeadConfig::gr00t_n15()
            },
            factorizer: FactorizerConfig {
                levels: vec![1, 2],
                iters: 3,
                ..Default::default()
            },
            vl: StandInConfig {
                pool: 1,
                max_words: 4,
                buckets: 32,
                ..Default::default()
            },
            embodiment: 0,
            state_indices: None,
            observation: Default::default(),
            object_place_dim: 0,
            foresight_history: 1,
            backbone: None,
        },
        train: PolicyTrainSettings {
            steps,
            batch_size: 4,
            lr: 1e-3,
            branch_lr: None,
            weight_decay: 1e-5,
            betas: [0.95, 0.999],
            eps: 1e-8,
            warmup_ratio: 0.05,
            decay: Default::default(),
            min_lr_ratio: 0.0,
            grad_clip: Some(1.0),
            seed: 5,
            checkpoint_every: 3,
            precompute: true,
            sampling: Default::default(),
            past_end: Default::default(),
        },
    }
}

/// A safetensors file's bytes with one `__metadata__` entry set to `value`.
fn with_metadata(bytes: &[u8], key: &str, value: &str) -> Vec<u8> {
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
    header["__metadata__"][key] = serde_json::Value::String(value.to_string());
    let mut text = serde_json::to_vec(&header).unwrap();
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + len..]);
    out
}

/// [`train`] started from the policy `init` (`--init`).
fn train_from(
    dir: &Path,
    foresight_seed: u64,
    config: &PolicyTrainConfig,
    run: &str,
    init: &Path,
) -> Result<Vec<PolicyStepReport>, oflow_trainer::TrainError> {
    let options = PolicyRunOptions {
        init: Some(init.to_path_buf()),
        ..Default::default()
    };
    train(dir, foresight_seed, config, run, options)
}

fn train(
    dir: &Path,
    foresight_seed: u64,
    config: &PolicyTrainConfig,
    run: &str,
    options: PolicyRunOptions,
) -> Result<Vec<PolicyStepReport>, oflow_trainer::TrainError> {
    let (data, frozen) = open_data(dir, foresight_seed, 3, config)?;
    let device = Device::flex();
    let mut reports = Vec::new();
    train_policy(
        config,
        serde_json::json!({}),
        &data,
        &frozen,
        &dir.join(run),
        &device,
        &options,
        |r| reports.push(r.clone()),
    )?;
    Ok(reports)
}

/// The stage-II data and frozen stages of [`setup_episodes`] for `config`.
fn open_data(
    dir: &Path,
    foresight_seed: u64,
    episodes: usize,
    config: &PolicyTrainConfig,
) -> Result<(PolicyData, Frozen), oflow_trainer::TrainError> {
    let (dataset, cache, foresight) = setup_episodes(dir, foresight_seed, episodes);
    let data = PolicyData::new(
        &dataset,
        cache,
        config.policy.head.action_horizon,
        config.policy.observation,
    )?;
    let frozen = load_foresight(
        &foresight,
        config.policy.factorizer.clone(),
        data.cache(),
        &Device::flex(),
    )?;
    Ok((data, frozen))
}

fn losses(dir: &Path, run: &str) -> Vec<(u64, f64)> {
    std::fs::read_to_string(dir.join(run).join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let r: PolicyStepReport = serde_json::from_str(l).unwrap();
            (r.step, r.loss)
        })
        .collect()
}

#[test]
fn resumed_run_reproduces_the_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    for precompute in [true, false] {
        let mut c = config(Variant::Oflow, 6);
        c.train.precompute = precompute;
        let (whole, part) = (format!("whole-{precompute}"), format!("part-{precompute}"));
        train(tmp.path(), 0, &c, &whole, PolicyRunOptions::default()).unwrap();
        train(
            tmp.path(),
            0,
            &c,
            &part,
            PolicyRunOptions {
                stop_after: Some(3),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(losses(tmp.path(), &part).len(), 3);
        train(
            tmp.path(),
            0,
            &c,
            &part,
            PolicyRunOptions {
                resume: true,
                ..Default::default()
            },
        )
        .unwrap();
        let (a, b) = (losses(tmp.path(), &whole), losses(tmp.path(), &part));
        assert_eq!(a.len(), 6);
        assert_eq!(a, b, "precompute = {precompute}");
        assert!(a.iter().all(|(_, l)| l.is_finite()));
        let read = |run: &str| std::fs::read(tmp.path().join(run).join(POLICY_FILE)).unwrap();
        let (a, b) = (read(&whole), read(&part));
        let (a, b) = (
            safetensors::SafeTensors::deserialize(&a).unwrap(),
            safetensors::SafeTensors::deserialize(&b).unwrap(),
        );
        let mut names = a.names();
        names.sort();
        let differing: Vec<&str> = names
            .iter()
            .filter(|n| a.tensor(n).unwrap().data() != b.tensor(n).unwrap().data())
            .copied()
            .collect();
        assert!(
            differing.is_empty(),
            "tensors differ after resume: {differing:?}"
        );
        assert_eq!(a.len(), b.len());
    }
    // A second start in the same folder is refused; a resume with another config too.
    let c = config(Variant::Oflow, 6);
    let err = train(tmp.path(), 0, &c, "whole-true", PolicyRunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("already holds a run"), "{err}");
    let mut other = c.clone();
    other.train.lr = 5e-4;
    let err = train(
        tmp.path(),
        0,
        &other,
        "whole-true",
        PolicyRunOptions {
            resume: true,
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("[train] section differs"), "{err}");
}

/// `oflow` and `no-oa` read one file of rollouts, written on two threads, and train exactly
/// the policies they train when they roll out themselves; a file made for another run is
/// refused by the field that differs, and a refused write leaves the earlier file as it was.
#[test]
fn shared_rollouts_train_the_policies_the_trainer_computes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    // 12 episodes of 12 frames: 144 frames, three batches of rollout noise (64, 64, 16).
    let episodes = 12;
    let device = Device::flex();
    let policy = |run: &str| std::fs::read(dir.join(run).join(POLICY_FILE)).unwrap();
    let run = |c: &PolicyTrainConfig, name: &str, rollouts: Option<&Path>| {
        let (data, frozen) = open_data(dir, 0, episodes, c)?;
        train_policy(
            c,
            serde_json::json!({}),
            &data,
            &frozen,
            &dir.join(name),
            &device,
            &PolicyRunOptions {
                rollouts: rollouts.map(Path::to_path_buf),
                ..Default::default()
            },
            |_| {},
        )
    };
    let write = |c: &PolicyTrainConfig, out: &Path, threads: usize| {
        let (data, frozen) = open_data(dir, 0, episodes, c)?;
        write_rollouts(c, &data, &frozen, out, &device, threads, |_| {})
    };
    let shared = dir.join("rollouts.safetensors");
    let summary = write(&config(Variant::Oflow, 3), &shared, 2).unwrap();
    assert_eq!(
        (summary.frames, summary.predicted, summary.threads),
        (144, 2, 2)
    );
    let one_thread = dir.join("one-thread.safetensors");
    write(&config(Variant::NoOa, 3), &one_thread, 1).unwrap();
    assert_eq!(
        std::fs::read(&shared).unwrap(),
        std::fs::read(&one_thread).unwrap(),
        "the threads' split or the variant changed the rollouts"
    );
    for variant in [Variant::Oflow, Variant::NoOa] {
        let c = config(variant, 3);
        let name = variant.name();
        run(&c, &format!("own-{name}"), None).unwrap();
        run(&c, &format!("shared-{name}"), Some(&shared)).unwrap();
        assert!(
            policy(&format!("own-{name}")) == policy(&format!("shared-{name}")),
            "{name}: the policy trained on the shared rollouts differs"
        );
    }

    let refused =
        |c: &PolicyTrainConfig, file: &Path| run(c, "refused", Some(file)).unwrap_err().to_string();
    let mut other_seed = config(Variant::Oflow, 3);
    other_seed.train.seed = 6;
    let err = refused(&other_seed, &shared);
    assert!(err.contains("oflow.seed is 5, this run needs 6"), "{err}");
    let mut history = config(Variant::NoOa, 3);
    history.policy.foresight_history = 2;
    let err = refused(&history, &shared);
    assert!(
        err.contains("oflow.history_frames is 1, this run needs 2"),
        "{err}"
    );
    let err = refused(&config(Variant::NoForesight, 3), &shared);
    assert!(
        err.contains("variant 'no-foresight' reads no foresight rollout"),
        "{err}"
    );
    let mut live = config(Variant::Oflow, 3);
    live.train.precompute = false;
    let err = refused(&live, &shared);
    assert!(err.contains("train.precompute = true"), "{err}");
    // Another dataset (3 episodes) under the same foresight seed.
    let small = tempfile::tempdir().unwrap();
    let (data, frozen) = open_data(small.path(), 0, 3, &config(Variant::Oflow, 3)).unwrap();
    let err = train_policy(
        &config(Variant::Oflow, 3),
        serde_json::json!({}),
        &data,
        &frozen,
        &small.path().join("refused"),
        &device,
        &PolicyRunOptions {
            rollouts: Some(shared.clone()),
            ..Default::default()
        },
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("oflow.foresight_sha256 is"), "{err}");
    // Not a rollouts file at all.
    let err = refused(
        &config(Variant::Oflow, 3),
        &dir.join("own-oflow").join(POLICY_FILE),
    );
    assert!(err.contains(POLICY_FILE), "{err}");

    // A refused write (plain rolls nothing out) keeps the earlier file and leaves no partial.
    let before = std::fs::read(&shared).unwrap();
    let err = write(&config(Variant::Plain, 3), &shared, 2)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("variant 'plain' reads no foresight rollout"),
        "{err}"
    );
    assert_eq!(std::fs::read(&shared).unwrap(), before);
    assert!(!dir.join("rollouts.safetensors.partial").exists());
}

#[test]
fn fine_tuning_from_plain_starts_exactly_where_plain_ended() {
    let tmp = tempfile::tempdir().unwrap();
    train(
        tmp.path(),
        0,
        &config(Variant::Plain, 3),
        "plain",
        PolicyRunOptions::default(),
    )
    .unwrap();
    let plain_file = tmp.path().join("plain").join(POLICY_FILE);
    let device = Device::flex();
    let (header, plain) = checkpoint::load(&plain_file, &device).unwrap();
    assert!(
        plain.foresight.is_none(),
        "a plain policy embeds no foresight"
    );
    assert_eq!(header.spec.head.objects, None);

    // The object branch added on top: zero values, so the same velocity to the last bit.
    let mut spec_head = header.spec.head.clone();
    spec_head.objects = Some(oflow_action_expert::ObjectBranchConfig {
        latent_dim: 8,
        frames: 2,
        levels: 2,
    });
    let mut head = spec_head.init(9, &device).unwrap();
    checkpoint::init_head_from(&plain_file, &mut head).unwrap();
    let vl = Tensor::<3>::random([2, 5, 12], Distribution::Normal(0.0, 1.0), &device);
    let state = Tensor::<3>::random([2, 1, 3], Distribution::Normal(0.0, 1.0), &device);
    let ids = Tensor::<1, Int>::from_ints([0, 0], &device);
    let objects = oflow_action_expert::ObjectTokens {
        tokens: Tensor::random([2, 6, 8], Distribution::Normal(0.0, 1.0), &device),
        frames: vec![0, 0, 0, 1, 1, 1],
        levels: vec![0, 1, 1, 0, 1, 1],
    };
    let actions = Tensor::<3>::random([2, 4, 4], Distribution::Normal(0.0, 1.0), &device);
    let before = plain
        .action_head
        .condition(vl.clone(), None, state.clone(), ids.clone(), None);
    let after = head.condition(vl, None, state, ids, Some(objects));
    let v0: Vec<f32> = plain
        .action_head
        .velocity(actions.clone(), &[100, 700], &before.unwrap())
        .unwrap()
        .into_data()
        .try_to_vec()
        .unwrap();
    let v1: Vec<f32> = head
        .velocity(actions, &[100, 700], &after.unwrap())
        .unwrap()
        .into_data()
        .try_to_vec()
        .unwrap();
    assert_eq!(v0, v1);

    // The trainer does the same through --init, for every variant; `oflow`'s new branch at
    // ten times the rate, on the same schedule; the ablations' tokens with a place code.
    for v in [Variant::Oflow, Variant::NoForesight, Variant::NoOa] {
        let mut cfg = config(v, 3);
        cfg.train.branch_lr = (v == Variant::Oflow).then_some(1e-2);
        cfg.policy.object_place_dim = if v == Variant::Oflow { 0 } else { 4 };
        let reports = train_from(tmp.path(), 0, &cfg, v.name(), &plain_file).unwrap();
        assert_eq!(reports.len(), 3, "{}", v.name());
        for r in &reports {
            match (r.branch_lr, cfg.train.branch_lr) {
                (Some(b), Some(_)) => assert!((b - 10.0 * r.lr).abs() < 1e-12, "{r:?}"),
                (None, None) => {}
                _ => panic!(
                    "{}: branch_lr {:?} logged for {r:?}",
                    v.name(),
                    cfg.train.branch_lr
                ),
            }
        }
        let (header, _) =
            checkpoint::load(&tmp.path().join(v.name()).join(POLICY_FILE), &device).unwrap();
        let width = header.spec.head.objects.map(|o| o.latent_dim);
        assert_eq!(
            (header.spec.object_place_dim, width),
            (
                cfg.policy.object_place_dim,
                Some(8 + cfg.policy.object_place_dim)
            ),
            "{}",
            v.name()
        );
        // Inference builds the same tokens (a width mismatch would be refused by the head).
        let file = tmp.path().join(v.name()).join(POLICY_FILE);
        let policy = Policy::load(&file, &LoadOptions::default(), &device).unwrap();
        let image = frame(3, 0);
        let out = policy.infer(&[push_input(&image)], 0).unwrap();
        assert_eq!(out.actions.len(), 1, "{}", v.name());
    }
    // A head that read other state indices, or tokens of another VL stand-in, is refused.
    let mut other_state = config(Variant::Oflow, 3);
    other_state.policy.state_indices = Some(vec![0, 1]);
    let mut other_vl = config(Variant::Plain, 3);
    other_vl.policy.vl.position_dim = 4;
    let mut zero_branch_lr = config(Variant::Oflow, 3);
    zero_branch_lr.train.branch_lr = Some(0.0);
    // A word window shorter than the data's instructions ("push the red square", 4 words)
    // would drop their tail unseen; as an init check it comes first.
    let mut short_words = config(Variant::Plain, 3);
    short_words.policy.vl.max_words = 2;
    for (run, cfg, needles) in [
        (
            "short-words",
            &short_words,
            &[
                "vl.max_words = 2",
                "\"push the red square\"",
                "has 4 words",
                "never read \"red square\"",
                "at least 4",
            ][..],
        ),
        (
            "zero-branch-lr",
            &zero_branch_lr,
            &["train.branch_lr = 0", "positive learning rate"][..],
        ),
        (
            "other-state",
            &other_state,
            &["--init", "indices all", "gives [0, 1]"][..],
        ),
        (
            "other-vl",
            &other_vl,
            &["--init", "[policy] vl and observation must match"][..],
        ),
    ] {
        let err = train_from(tmp.path(), 0, cfg, run, &plain_file)
            .unwrap_err()
            .to_string();
        assert!(needles.iter().all(|n| err.contains(n)), "{run}: {err}");
    }
    // A longer word window only adds word slots, and a word slot code may be added: the
    // base's weights start it unchanged.
    let mut more_words = config(Variant::Plain, 3);
    more_words.policy.vl.max_words = 6;
    more_words.policy.vl.word_position_dim = 4;
    train_from(tmp.path(), 0, &more_words, "more-words", &plain_file).unwrap();
    // The continued policy names what it started from and counts its steps.
    let meta = |file: &Path| checkpoint::read_header(file).unwrap().metadata;
    let (base_meta, more_meta) = (
        meta(&plain_file),
        meta(&tmp.path().join("more-words").join(POLICY_FILE)),
    );
    assert_eq!(
        more_meta.get(checkpoint::KEY_INIT_STEPS),
        base_meta.get(checkpoint::KEY_STEP)
    );
    assert_eq!(
        more_meta
            .get(checkpoint::KEY_INIT_SHA256)
            .map(String::as_str),
        Some(
            oflow_core::artifact::sha256_file(&plain_file)
                .unwrap()
                .as_str()
        )
    );
    assert_eq!(base_meta.get(checkpoint::KEY_INIT_STEPS), None);
    // A malformed step count in the init's provenance is refused by key and value, not
    // silently counted as 0.
    let bad_step = tmp.path().join("bad-step.safetensors");
    std::fs::write(
        &bad_step,
        with_metadata(
            &std::fs::read(&plain_file).unwrap(),
            checkpoint::KEY_STEP,
            "12x",
        ),
    )
    .unwrap();
    let err = train_from(tmp.path(), 0, &more_words, "bad-step", &bad_step)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("bad-step.safetensors")
            && err.contains(checkpoint::KEY_STEP)
            && err.contains("\"12x\"")
            && err.contains("non-negative integer"),
        "{err}"
    );
    assert!(!tmp.path().join("bad-step").join(POLICY_FILE).exists());
    // It may not shrink: the base learned to read the words beyond the shorter window.
    let err = train_from(
        tmp.path(),
        0,
        &config(Variant::Plain, 3),
        "fewer-words",
        &tmp.path().join("more-words").join(POLICY_FILE),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("--init") && err.contains("only vl.max_words may grow"),
        "{err}"
    );
    // Nor may its word slot code change once it has one.
    let mut other_code = more_words.clone();
    other_code.policy.vl.word_position_dim = 8;
    let err = train_from(
        tmp.path(),
        0,
        &other_code,
        "other-word-code",
        &tmp.path().join("more-words").join(POLICY_FILE),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("word_position_dim: 4"), "{err}");
    // A policy trained with another foresight checkpoint is refused as an init.
    let err = train_from(
        tmp.path(),
        1,
        &config(Variant::Oflow, 3),
        "other-foresight",
        &tmp.path().join("oflow").join(POLICY_FILE),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("--init") && err.contains("sha256") && err.contains("foresight-1"),
        "{err}"
    );
}

#[test]
fn policies_refuse_mismatches_bad_observations_and_non_finite_actions() {
    let tmp = tempfile::tempdir().unwrap();
    train(
        tmp.path(),
        0,
        &config(Variant::Oflow, 3),
        "oflow",
        PolicyRunOptions::default(),
    )
    .unwrap();
    let file = tmp.path().join("oflow").join(POLICY_FILE);
    let device = Device::flex();
    let policy = Policy::load(&file, &LoadOptions::default(), &device).unwrap();
    assert_eq!(
        (policy.horizon(), policy.action_dim(), policy.state_dim()),
        (4, 2, 2)
    );
    let image = frame(3, 0);
    let good = push_input(&image);
    let out = policy.infer(&[good, good], 7).unwrap();
    assert_eq!(out.actions.len(), 2);
    assert_eq!(out.actions[0].len(), 4 * 2);
    let again = policy.infer(&[good, good], 7).unwrap();
    assert_eq!(
        out.actions, again.actions,
        "same inputs and seed, same chunks"
    );
    assert_eq!(policy.infer(&[good], 7).unwrap().actions[0].len(), 8);
    // Actions come back in the data's range (min-max, clamped).
    for a in out.actions[0].chunks(2) {
        assert!(
            (0.5..=0.7).contains(&a[0]) && (0.0..=1.0).contains(&a[1]),
            "{a:?}"
        );
    }
    assert!(out.latency.total_ms > 0.0 && out.latency.foresight_ms > 0.0);

    let err = |r: Result<oflow_policy::Inference, PolicyError>| r.unwrap_err().to_string();
    let short = PolicyInput {
        state: &[1.0],
        ..good
    };
    let e = err(policy.infer(&[good, short], 0));
    assert!(
        e.contains("'state'") && e.contains("observation 1") && e.contains("expects 2"),
        "{e}"
    );
    let nan = PolicyInput {
        state: &[f32::NAN, 1.0],
        ..good
    };
    assert!(err(policy.infer(&[nan], 0)).contains("non-finite"));
    let big = vec![0u8; 42 * 42 * 3];
    let wrong = PolicyInput {
        image: RgbRef {
            width: 42,
            height: 42,
            data: &big,
        },
        ..good
    };
    let e = err(policy.infer(&[wrong], 0));
    assert!(e.contains("'image'") && e.contains("2x2 grid"), "{e}");

    // Trained with foresight-0: a different stage-I file is refused, naming both hashes.
    let (_, _, other) = setup(tmp.path(), 1);
    let e = Policy::load(
        &file,
        &LoadOptions {
            expect_foresight: Some(other.clone()),
            ..Default::default()
        },
        &device,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("was trained with the foresight checkpoint of sha256")
            && e.contains("foresight-1"),
        "{e}"
    );
    // Not a policy at all.
    let e = Policy::load(&other, &LoadOptions::default(), &device)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("is 'foresight', expected 'policy'"), "{e}");
    // A truncated file.
    let bytes = std::fs::read(&file).unwrap();
    let cut = tmp.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = Policy::load(&cut, &LoadOptions::default(), &device)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("cut.safetensors") && e.contains("truncated"),
        "{e}"
    );

    // Weights that produce NaN: an error, never NaN actions.
    let (header, mut weights) = checkpoint::load(&file, &device).unwrap();
    let bias = &mut weights.action_head.action_decoder.layer2.bias;
    let dims = bias.val().dims();
    *bias = Param::from_tensor(Tensor::full(dims, f32::NAN, &device));
    let broken = tmp.path().join("nan.safetensors");
    std::fs::write(
        &broken,
        checkpoint::to_bytes(&weights, &header.spec, &header.metadata).unwrap(),
    )
    .unwrap();
    let policy = Policy::load(&broken, &LoadOptions::default(), &device).unwrap();
    let e = err(policy.infer(&[good], 0));
    assert!(
        e.contains("non-finite action") && e.contains("no actions were returned"),
        "{e}"
    );
}

#[test]
fn a_plain_policy_needs_only_the_encoder() {
    let tmp = tempfile::tempdir().unwrap();
    let (dataset, cache, _) = setup(tmp.path(), 0);
    let device = Device::flex();
    let data = PolicyData::new(&dataset, cache, 4, Default::default()).unwrap();
    let frozen =
        oflow_trainer::stage2::Frozen::encoder_only(encoder_spec(), data.cache(), &device).unwrap();
    let run = |variant: Variant, dir: &str| {
        train_policy(
            &config(variant, 2),
            serde_json::json!({}),
            &data,
            &frozen,
            &tmp.path().join(dir),
            &device,
            &PolicyRunOptions::default(),
            |_| {},
        )
    };
    run(Variant::Plain, "plain").unwrap();
    let header = checkpoint::read_header(&tmp.path().join("plain").join(POLICY_FILE)).unwrap();
    assert!(
        !header
            .metadata
            .contains_key(checkpoint::KEY_FORESIGHT_SHA256)
    );
    let e = run(Variant::Oflow, "oflow").unwrap_err().to_string();
    assert!(
        e.contains("variant 'oflow'") && e.contains("--foresight"),
        "{e}"
    );
    // Another encoder than the cache's is refused, naming both.
    let other = EncoderSpec::PixelPatch(PixelPatchConfig {
        patch: 14,
        dim: 4,
        seed: 1,
        position_dim: 4,
        position_scale: 1.0,
        cells: 0,
    });
    let e = oflow_trainer::stage2::Frozen::encoder_only(other, data.cache(), &device)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("encoder"), "{e}");
}

/// The privileged diagnostic: a `plain` head reads `observation.environment_state` as its state
/// and never the image (two different images give the same chunk); other variants, and a
/// dataset without the column, are refused by name.
#[test]
fn the_privileged_state_policy_ignores_images_and_needs_the_column() {
    use oflow_policy::ObservationSource;
    // The policy crate knows no datasets, so it spells the LeRobot keys itself: they must agree.
    assert_eq!(ObservationSource::Camera.state_key(), oflow_data::STATE_KEY);
    assert_eq!(
        ObservationSource::EnvironmentState.state_key(),
        oflow_data::ENV_STATE_KEY
    );
    let tmp = tempfile::tempdir().unwrap();
    let mut c = config(Variant::Plain, 3);
    c.policy.observation = ObservationSource::EnvironmentState;
    train(tmp.path(), 0, &c, "privileged", PolicyRunOptions::default()).unwrap();
    let device = Device::flex();
    let file = tmp.path().join("privileged").join(POLICY_FILE);
    let policy = Policy::load(&file, &LoadOptions::default(), &device).unwrap();
    assert_eq!(
        policy.spec().observation,
        ObservationSource::EnvironmentState
    );
    assert_eq!(policy.state_dim(), 3, "the environment state's width");
    let (a, b) = (frame(3, 0), frame(9, 2));
    let input = |image: &[u8]| -> Vec<f32> {
        let inputs = [PolicyInput {
            image: RgbRef {
                width: SIDE as u32,
                height: SIDE as u32,
                data: image,
            },
            state: &[3.0, 1.0, 6.0],
            instruction: "push",
            history: &[],
        }];
        policy.infer(&inputs, 11).unwrap().actions.remove(0)
    };
    assert_eq!(input(&a), input(&b), "the image must not matter");

    c.policy.variant = Variant::NoForesight;
    let e = train(tmp.path(), 0, &c, "bad", PolicyRunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("observation") && e.contains("plain"), "{e}");

    // A dataset without the column is refused, naming it.
    let dir = tmp.path().join("no-env");
    let spec = dataset_spec(&["x"], &["dx"], &[]);
    let mut writer = DatasetWriter::create(&dir.join("data"), spec, false).unwrap();
    let frames: Vec<FrameRecord> = (0..6)
        .map(|f| FrameRecord {
            images: vec![frame(f, 0)],
            state: vec![f as f32],
            action: vec![0.5],
            environment_state: vec![],
        })
        .collect();
    writer.add_episode("push", &frames).unwrap();
    writer.finish().unwrap();
    let dataset = LeRobotDataset::open(&dir.join("data")).unwrap();
    let encoder = ImageEncoder::from_spec(&encoder_spec(), &device).unwrap();
    let options = EncodeOptions {
        dtype: LatentDtype::F32,
        ..Default::default()
    };
    encode_dataset(
        &dataset,
        &encoder,
        &device,
        &dir.join("latents"),
        &options,
        |_| {},
    )
    .unwrap();
    let cache = LatentCache::open(&dir.join("latents")).unwrap();
    let e = PolicyData::new(&dataset, cache, 4, ObservationSource::EnvironmentState)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("observation.environment_state"), "{e}");
}

/// A foresight conditioned on two frames: the policy records the history and stage I's
/// stride, trains with the object tokens precomputed or not, reads the earlier image (another
/// one changes the chunk) and refuses an observation without it by name. `no-foresight`
/// rolls nothing out and keeps reading one frame.
#[test]
fn a_foresight_history_reads_earlier_frames_at_stage_ones_stride() {
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    // Enough steps for the zero-initialized object branch to pass its tokens on (its
    // output projection moves first, its values only after).
    let mut c = config(Variant::Oflow, 12);
    c.policy.foresight_history = 2;
    train(tmp.path(), 0, &c, "history", PolicyRunOptions::default()).unwrap();
    c.train.precompute = false;
    train(
        tmp.path(),
        0,
        &c,
        "history-live",
        PolicyRunOptions::default(),
    )
    .unwrap();
    let file = tmp.path().join("history").join(POLICY_FILE);
    let policy = Policy::load(&file, &LoadOptions::default(), &device).unwrap();
    assert_eq!(policy.history_frames(), 2);
    assert_eq!(
        policy.history_stride(),
        2,
        "the setup's stage I trains at stride 2"
    );
    let (current, a, b) = (frame(4, 0), frame(0, 0), frame(7, 1));
    let with = |earlier: &[u8]| -> Vec<f32> {
        let history = [RgbRef {
            width: SIDE as u32,
            height: SIDE as u32,
            data: earlier,
        }];
        let input = PolicyInput {
            history: &history,
            ..push_input(&current)
        };
        policy.infer(&[input], 3).unwrap().actions.remove(0)
    };
    assert_eq!(with(&a), with(&a), "the same inputs give the same chunk");
    // The earlier frame reaches the rollout. The chunk alone cannot show it: after 12 steps
    // the zero-initialized branch moves it by a float rounding at most, and the setup's
    // briefly trained stage I leans on the current frame. So the check is made on the
    // predicted frames, over all their values.
    let predicted = |earlier: &[u8]| {
        let images = [
            RgbRef {
                width: SIDE as u32,
                height: SIDE as u32,
                data: earlier,
            },
            RgbRef {
                width: SIDE as u32,
                height: SIDE as u32,
                data: &current,
            },
        ];
        let latents = policy.encoder().encode(&images, &device).unwrap();
        let [_, l, ch] = latents.dims();
        policy
            .conditioner()
            .foresight()
            .expect("oflow rolls the foresight out")
            .rollout_history(
                latents.reshape([1, 2, l, ch]),
                &mut rng_for(3, 0, Stream::Sampling),
            )
            .unwrap()
    };
    let (pa, pb) = (predicted(&a), predicted(&b));
    assert_eq!(
        pa.clone().into_data(),
        predicted(&a).into_data(),
        "the same history gives the same rollout"
    );
    let moved = (pa - pb).abs().max().into_scalar::<f32>();
    assert!(
        moved > 0.0,
        "the earlier frame must reach the rollout: the predicted frames did not move"
    );
    let e = policy
        .infer(&[push_input(&current)], 3)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("'history'") && e.contains("0 earlier images") && e.contains("reads 1"),
        "{e}"
    );

    let mut c = config(Variant::NoForesight, 3);
    c.policy.foresight_history = 2;
    train(tmp.path(), 0, &c, "nf", PolicyRunOptions::default()).unwrap();
    let file = tmp.path().join("nf").join(POLICY_FILE);
    let policy = Policy::load(&file, &LoadOptions::default(), &device).unwrap();
    assert_eq!(policy.history_frames(), 1);
    policy.infer(&[push_input(&current)], 3).unwrap();
}

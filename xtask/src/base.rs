//! `cargo xtask train-base [--run-dir DIR] [--install]`: the `plain` base policy that
//! `cargo xtask demo` fine-tunes every variant from, the stand-in for a pretrained VLA (OFlow
//! fine-tunes GR00T N1.5; this project has no pretrained VLA, so it ships its own base).
//!
//! It runs what a person could type: `oflow sim collect` ([`BASE_EPISODES_PER_TASK`] expert
//! demonstrations of every task, seed 0), `oflow encode-dataset` with the shipped encoder,
//! `oflow train-policy --variant plain --config configs/base-policy.toml` (the first phase, in
//! `policy/`), then the continuations of [`BASE_CONTINUATIONS`], each the same command with its
//! config and `--init` the previous phase's result (`continue/`: all 16 words; `words/` and
//! `words-anneal/`: the word slot code), resuming whatever an interrupted run left.
//! `--continue-from FILE` skips the first phase and continues FILE instead: the shipped base
//! is the continuations run on the earlier shipped base, whose first phase read 12 words of
//! each instruction (docs/POLICY.md). `--install` then writes the result to [`SHIPPED_BASE`] with the
//! paths in its recorded config made portable (the encoder folder relative to the installed
//! file, the dataset relative to the workspace), and prints its SHA-256 for docs/POLICY.md and
//! the test that checks it. It does not evaluate the base: `oflow eval` does.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};
use serde_json::Value;

use crate::demo::{Progress, encode_dataset, plain_base_cmd, write_encoder_of};
use crate::{cargo, oflow_bin, phase, root, run_cmd};

/// The shipped base, relative to the workspace root.
pub(crate) const SHIPPED_BASE: &str = "configs/policies/sim-plain-base.safetensors";
/// The base's first stage-II phase, from scratch.
pub(crate) const BASE_CONFIG: &str = "configs/base-policy.toml";
/// The phases after the first, in order, each from the previous one's policy (`--init`):
/// its config and its run folder under the base's folder.
pub(crate) const BASE_CONTINUATIONS: [(&str, &str); 3] = [
    ("configs/base-policy-continue.toml", "continue"),
    ("configs/base-policy-words.toml", "words"),
    ("configs/base-policy-words-anneal.toml", "words-anneal"),
];
/// The encoder the shipped base reads (configs/demo.toml's `[encoder]`).
pub(crate) const BASE_ENCODER: &str = "configs/encoders/sim-mim.toml";
/// Demonstrations per task the base trains on: 600 (67,394 frames) act where 100 do not
/// (docs/BENCHMARKS.md, "Smaller batches find the target sooner", K2-K4).
pub(crate) const BASE_EPISODES_PER_TASK: usize = 600;

struct Options {
    run_dir: PathBuf,
    install: bool,
    continue_from: Option<PathBuf>,
    install_from: Option<PathBuf>,
}

fn parse(args: &[String]) -> Result<Options> {
    let mut o = Options {
        run_dir: root().join("runs/base"),
        install: false,
        continue_from: None,
        install_from: None,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--run-dir" => {
                o.run_dir = PathBuf::from(it.next().context("--run-dir needs a folder")?);
            }
            "--install" => o.install = true,
            "--continue-from" => {
                o.continue_from = Some(policy_file_arg(it.next(), a, "a first phase")?);
            }
            "--install-from" => {
                o.install_from = Some(policy_file_arg(it.next(), a, "a finished base")?);
            }
            other => bail!(
                "unknown option '{other}' (expected --run-dir DIR, --install, --continue-from FILE, --install-from FILE)"
            ),
        }
    }
    Ok(o)
}

/// The existing policy file that follows `flag` on the command line.
fn policy_file_arg(value: Option<&String>, flag: &str, what: &str) -> Result<PathBuf> {
    let file =
        PathBuf::from(value.with_context(|| format!("{flag} needs a policy file ({what})"))?);
    if !file.is_file() {
        bail!("{flag} {}: no such policy file", file.display());
    }
    Ok(file)
}

/// Install `from` as [`SHIPPED_BASE`] (see [`install`]) and say what to update.
fn install_shipped(from: &Path, first: Option<&Path>) -> Result<()> {
    let to = root().join(SHIPPED_BASE);
    let sha = install(from, &to, &root().join("configs/encoders/sim-mim"), first)?;
    eprintln!(
        "installed {} (sha256 {sha}): update docs/POLICY.md and tests/tests/configs.rs",
        to.display()
    );
    Ok(())
}

pub fn run(args: &[String]) -> Result<()> {
    let o = parse(args)?;
    if let Some(file) = &o.install_from {
        // A base trained by these phases elsewhere (another machine, a manual run): install
        // it without training, recording the first phase it continued when it does not.
        return install_shipped(file, o.continue_from.as_deref());
    }
    std::fs::create_dir_all(&o.run_dir)?;
    phase("build oflow (release)", || {
        run_cmd(cargo().args(["build", "--release", "-p", "oflow-cli"]))
    })?;
    let oflow = oflow_bin("release");
    let mut progress = Progress::new(&o.run_dir)?;
    let first = match &o.continue_from {
        Some(file) => {
            // The file may be the installed base that --install replaces: continue a copy.
            let copy = o.run_dir.join("first-phase.safetensors");
            let bytes =
                std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
            match std::fs::read(&copy) {
                Ok(kept) if kept != bytes => bail!(
                    "{} continues another first phase than {}: pass another --run-dir",
                    o.run_dir.display(),
                    file.display()
                ),
                Ok(_) => {}
                Err(_) => oflow_core::artifact::write_atomic(&copy, &bytes)?,
            }
            Some(copy)
        }
        None => None,
    };
    let policy = train(
        &oflow,
        &o.run_dir,
        &root().join(BASE_ENCODER),
        first.as_deref(),
        &mut progress,
    )?;
    if o.install {
        install_shipped(&policy, None)?;
    }
    Ok(())
}

/// Collect, encode and train the base in `dir` with the encoder file `encoder` (an
/// `[encoder]` table); returns the policy file. With `first`, that policy stands for the first
/// phase, which is not trained. Each phase is skipped when `progress` says an earlier
/// invocation finished it, and a training resumes from its last checkpoint.
pub(crate) fn train(
    oflow: &Path,
    dir: &Path,
    encoder: &Path,
    first: Option<&Path>,
    progress: &mut Progress,
) -> Result<PathBuf> {
    let mut cmd = prepare(oflow, dir, encoder, progress)?;
    let first = match first {
        Some(file) => file.to_path_buf(),
        None => {
            progress.step("base: train the plain policy", || run_cmd(&mut cmd))?;
            first_phase_file(dir)
        }
    };
    continue_all(oflow, dir, &first, progress)?;
    Ok(policy_file(dir))
}

/// Run every phase of [`BASE_CONTINUATIONS`] in `dir` (collected and encoded by [`prepare`]),
/// the first from the policy `first`; each is skipped when `progress` says it finished, and
/// resumes a checkpoint it left.
pub(crate) fn continue_all(
    oflow: &Path,
    dir: &Path,
    first: &Path,
    progress: &mut Progress,
) -> Result<()> {
    let mut init = first.to_path_buf();
    for (i, (config, run)) in BASE_CONTINUATIONS.iter().enumerate() {
        // The first keeps its name from when it was the only one: a progress file of that
        // time still skips it.
        let name = match i {
            0 => "base: continue the plain policy".to_string(),
            _ => format!("base: continue the plain policy ({run})"),
        };
        let mut cmd = continue_cmd(oflow, dir, config, run, &init);
        progress.step(&name, || run_cmd(&mut cmd))?;
        init = phase_file(dir, run);
    }
    Ok(())
}

/// The first phase's policy file in the run folder `dir`.
pub(crate) fn first_phase_file(dir: &Path) -> PathBuf {
    dir.join("policy").join("policy.safetensors")
}

/// The policy file of the continuation phase whose run folder is `run`, in `dir`.
pub(crate) fn phase_file(dir: &Path, run: &str) -> PathBuf {
    dir.join(run).join("policy.safetensors")
}

/// The base's policy file (the last phase's) in the run folder `dir`.
pub(crate) fn policy_file(dir: &Path) -> PathBuf {
    phase_file(dir, BASE_CONTINUATIONS[BASE_CONTINUATIONS.len() - 1].1)
}

/// The `oflow train-policy` command of the continuation with `config` in `dir/run`, from the
/// policy `init`; it resumes a checkpoint left there.
fn continue_cmd(oflow: &Path, dir: &Path, config: &str, run: &str, init: &Path) -> Command {
    let run = dir.join(run);
    let mut cmd = plain_base_cmd(
        oflow,
        &root().join(config),
        &dir.join("encoder.toml"),
        &dir.join("data"),
        &dir.join("latents"),
        &run,
    );
    cmd.arg("--init").arg(init);
    if run.join("trainer_state.json").exists() {
        cmd.arg("--resume");
    }
    cmd
}

/// Collect and encode the base's demonstrations in `dir` (phases of `progress`) and return
/// the `oflow train-policy` command that trains it (resuming a checkpoint left in `dir`), for
/// a caller that runs it beside other work.
pub(crate) fn prepare(
    oflow: &Path,
    dir: &Path,
    encoder: &Path,
    progress: &mut Progress,
) -> Result<Command> {
    let data = dir.join("data");
    let latents = dir.join("latents");
    let run = dir.join("policy");
    std::fs::create_dir_all(dir)?;
    progress.step("base: collect demonstrations", || {
        run_cmd(
            Command::new(oflow)
                .args([
                    "sim",
                    "collect",
                    "--overwrite",
                    "--task",
                    "all",
                    "--seed",
                    "0",
                ])
                .args(["--episodes", &BASE_EPISODES_PER_TASK.to_string()])
                .args(["--size", "112", "--out"])
                .arg(&data),
        )
    })?;
    let encoder_file = dir.join("encoder.toml");
    write_encoder_of(encoder, &encoder_file)?;
    progress.step("base: encode the demonstrations", || {
        encode_dataset(oflow, &data, &encoder_file, &latents)
    })?;
    let mut cmd = plain_base_cmd(
        oflow,
        &root().join(BASE_CONFIG),
        &encoder_file,
        &data,
        &latents,
        &run,
    );
    if run.join("trainer_state.json").exists() {
        cmd.arg("--resume");
    }
    Ok(cmd)
}

/// Copy the policy `from` to `to`, with its recorded config's encoder folder replaced by
/// `encoder_dir` relative to `to`'s folder and its dataset paths relative to the workspace,
/// so the file names no folder of the machine that trained it. The tensors are the same
/// bytes. With `first`, the policy `from` continued (`--init`): recorded as its
/// `oflow.init_sha256` and `oflow.init_steps` when the file does not say, refused when it
/// names another. Returns the SHA-256 of the written file.
pub(crate) fn install(
    from: &Path,
    to: &Path,
    encoder_dir: &Path,
    first: Option<&Path>,
) -> Result<String> {
    let provenance = match first {
        Some(first) => Some((
            oflow_core::artifact::sha256_file(first)
                .with_context(|| format!("reading {}", first.display()))?,
            trained_steps(first)?,
        )),
        None => None,
    };
    let bytes = std::fs::read(from).with_context(|| format!("reading {}", from.display()))?;
    let (mut header, data) = split(&bytes, from)?;
    let metadata = header
        .get_mut("__metadata__")
        .and_then(Value::as_object_mut)
        .with_context(|| {
            format!(
                "{}: no __metadata__ in its safetensors header",
                from.display()
            )
        })?;
    let config_text = metadata
        .get("oflow.config")
        .and_then(Value::as_str)
        .with_context(|| {
            format!(
                "{}: no oflow.config metadata (not a policy?)",
                from.display()
            )
        })?;
    let mut config: Value = serde_json::from_str(config_text)
        .with_context(|| format!("{}: oflow.config is not JSON", from.display()))?;
    let folder = to.parent().unwrap_or(Path::new(""));
    let weights = &mut config["policy"]["encoder"]["weights"];
    if weights.is_string() {
        *weights = Value::String(relative(encoder_dir, folder)?);
    }
    for key in ["dataset", "cache"] {
        let path = &mut config["data"][key];
        if let Some(p) = path.as_str() {
            let p = Path::new(p);
            let portable = p
                .strip_prefix(root())
                .ok()
                .or_else(|| p.file_name().map(Path::new))
                .unwrap_or(p);
            *path = Value::String(portable.to_string_lossy().into_owned());
        }
    }
    metadata.insert(
        "oflow.config".into(),
        Value::String(serde_json::to_string(&config)?),
    );
    if let Some((sha, steps)) = provenance {
        match metadata.get("oflow.init_sha256").and_then(Value::as_str) {
            Some(recorded) if recorded != sha => bail!(
                "{}: it continued the policy of sha256 {recorded}, not {} (sha256 {sha})",
                from.display(),
                first.expect("provenance comes from first").display()
            ),
            Some(_) => {}
            None => {
                metadata.insert("oflow.init_sha256".into(), Value::String(sha));
                metadata.insert("oflow.init_steps".into(), Value::String(steps.to_string()));
            }
        }
    }
    let mut head = serde_json::to_vec(&header)?;
    // The data section stays 8-byte aligned, as safetensors writers keep it.
    while head.len() % 8 != 0 {
        head.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + head.len() + data.len());
    out.extend_from_slice(&(head.len() as u64).to_le_bytes());
    out.extend_from_slice(&head);
    out.extend_from_slice(data);
    // Atomic: a failure never leaves half a file at `to` or loses the one there.
    oflow_core::artifact::write_atomic(to, &out)?;
    Ok(oflow_core::artifact::sha256_bytes(&out))
}

/// A safetensors file's JSON header and its data section.
fn split<'a>(bytes: &'a [u8], path: &Path) -> Result<(Value, &'a [u8])> {
    let len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .with_context(|| format!("{}: shorter than a safetensors header", path.display()))?;
    let head = bytes.get(8..8 + len).with_context(|| {
        format!(
            "{}: its header claims {len} bytes, the file has {}",
            path.display(),
            bytes.len()
        )
    })?;
    let header = serde_json::from_slice(head)
        .with_context(|| format!("{}: the safetensors header is not JSON", path.display()))?;
    Ok((header, &bytes[8 + len..]))
}

/// The steps a policy file's weights were trained for in all: its run's `oflow.step` plus the
/// `oflow.init_steps` of the policy that run started from (`--init`), if any.
pub(crate) fn trained_steps(path: &Path) -> Result<u64> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (header, _) = split(&bytes, path)?;
    let read = |key: &str| {
        header["__metadata__"][key]
            .as_str()
            .map(|s| {
                s.parse::<u64>()
                    .with_context(|| format!("{}: {key} = {s:?} is not a count", path.display()))
            })
            .transpose()
    };
    let own = read("oflow.step")?
        .with_context(|| format!("{}: no oflow.step metadata", path.display()))?;
    Ok(own + read("oflow.init_steps")?.unwrap_or(0))
}

/// `target` relative to the folder `from` (both made absolute against the workspace).
fn relative(target: &Path, from: &Path) -> Result<String> {
    let absolute = |p: &Path| {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            root().join(p)
        }
    };
    let (target, from) = (absolute(target), absolute(from));
    let common = target
        .components()
        .zip(from.components())
        .take_while(|(a, b)| a == b)
        .count();
    if common == 0 {
        bail!(
            "{} and {} share no folder: cannot name one relative to the other",
            target.display(),
            from.display()
        );
    }
    let mut rel = PathBuf::new();
    for _ in from.components().skip(common) {
        rel.push("..");
    }
    for c in target.components().skip(common) {
        rel.push(c);
    }
    Ok(rel.to_string_lossy().into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_climb_out_of_the_installed_folder() {
        let r = root();
        assert_eq!(
            relative(
                &r.join("configs/encoders/sim-mim"),
                &r.join("configs/policies")
            )
            .unwrap(),
            "../encoders/sim-mim"
        );
        assert_eq!(relative(&r.join("a/b"), &r.join("a/b")).unwrap(), "");
    }

    #[test]
    fn install_rewrites_only_the_recorded_paths() {
        let tmp = std::env::temp_dir().join(format!("oflow-install-{}", std::process::id()));
        std::fs::create_dir_all(&tmp).unwrap();
        let config = serde_json::json!({
            "data": {"dataset": root().join("runs/base/data"), "cache": "/elsewhere/latents"},
            "policy": {"encoder": {"kind": "dinov2", "weights": root().join("configs/encoders/sim-mim")}},
        });
        // A one-tensor safetensors file with `metadata`, and its header.
        let policy_file = |metadata: Value| {
            let header = serde_json::json!({
                "__metadata__": metadata,
                "w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
            });
            let head = serde_json::to_vec(&header).unwrap();
            let mut file = (head.len() as u64).to_le_bytes().to_vec();
            file.extend_from_slice(&head);
            file.extend_from_slice(&[1, 2, 3, 4, 5, 6, 7, 8]);
            (file, header)
        };
        let (file, header) = policy_file(serde_json::json!(
            {"oflow.config": config.to_string(), "oflow.step": "7", "oflow.init_steps": "40"}
        ));
        let from = tmp.join("policy.safetensors");
        std::fs::write(&from, &file).unwrap();
        let to = tmp.join("policies/base.safetensors");
        let sha = install(&from, &to, &tmp.join("enc"), None).unwrap();
        let written = std::fs::read(&to).unwrap();
        assert_eq!(sha, oflow_core::artifact::sha256_bytes(&written));
        let (h, data) = split(&written, &to).unwrap();
        assert_eq!(data, &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(
            (written.len() - data.len() - 8) % 8,
            0,
            "the data stays aligned"
        );
        assert_eq!(h["w"], header["w"]);
        assert_eq!(
            trained_steps(&to).unwrap(),
            47,
            "its own steps and its init's"
        );
        let c: Value =
            serde_json::from_str(h["__metadata__"]["oflow.config"].as_str().unwrap()).unwrap();
        assert_eq!(c["policy"]["encoder"]["weights"], "../enc");
        assert_eq!(c["data"]["dataset"], "runs/base/data");
        assert_eq!(c["data"]["cache"], "latents");
        // A continued policy that does not say what it continued gets the first phase's
        // provenance; one that names another first phase is refused.
        let (second, _) = policy_file(serde_json::json!(
            {"oflow.config": config.to_string(), "oflow.step": "5"}
        ));
        let second_file = tmp.join("second.safetensors");
        std::fs::write(&second_file, &second).unwrap();
        let continued = tmp.join("policies/continued.safetensors");
        install(&second_file, &continued, &tmp.join("enc"), Some(&to)).unwrap();
        assert_eq!(trained_steps(&continued).unwrap(), 5 + 47);
        let err = install(
            &continued,
            &tmp.join("again.safetensors"),
            &tmp,
            Some(&from),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("continued the policy of sha256"), "{err}");
        // Not a safetensors file: an error naming it, nothing written.
        std::fs::write(tmp.join("bad.safetensors"), b"xx").unwrap();
        let err = install(
            &tmp.join("bad.safetensors"),
            &tmp.join("out.safetensors"),
            &tmp,
            None,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("bad.safetensors"), "{err}");
        assert!(!tmp.join("out.safetensors").exists());
        let _ = std::fs::remove_dir_all(&tmp);
    }
}

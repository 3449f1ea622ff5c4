//! The foresight's predicted frames for every stage-II training frame, computed once and read
//! by every variant that rolls the foresight out.
//!
//! `oflow` and `no-oa` precompute their object tokens from the same rollouts: the same frames,
//! the same history, the same noise per batch of 64 frames (the trainer's precompute batch).
//! Only what they make of the predicted frames differs (hierarchical prototypes, pooled
//! patches). The rollout is most of that work, so [`write_rollouts`] does it once (on
//! several threads) into a one-tensor safetensors file, and
//! [`train_policy`](crate::stage2::train_policy) with
//! [`PolicyRunOptions::rollouts`](crate::stage2::PolicyRunOptions::rollouts) reads it instead
//! of rolling out. The object tokens, and so the trained policy, are bit-identical to the
//! trainer's own precomputation.
//!
//! The file records everything a rollout depends on ([`RolloutKey`]: the foresight checkpoint,
//! the dataset and the encoder of its latents, the history, the seed), and a trainer refuses a
//! file made for anything else, naming the field. It holds predicted latents only, no object
//! tokens and no policy.
//!
//! ```text
//! FILE.safetensors   tensor "predicted" [frames, M, L, C] f32 (raw latent space),
//!                    frames in the dataset's order; __metadata__: the RolloutKey
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use burn::tensor::{Device, Tensor, TensorData};
use oflow_latents::{LatentDtype, ShardReader, ShardWriter};
use oflow_policy::{Conditioner, PolicySpec};

use crate::TrainError;
use crate::stage2::{
    Frozen, PRECOMPUTE_BATCH, PolicyData, PolicyTrainConfig, precompute_batch, resolve_spec,
};

/// The tensor of a rollouts file.
pub const ROLLOUTS_TENSOR: &str = "predicted";
/// `oflow.kind` of a rollouts file.
pub const ROLLOUTS_KIND: &str = "rollouts";

/// What a file of rollouts was computed from; two rollouts with equal keys are equal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RolloutKey {
    /// SHA-256 of the foresight checkpoint (its weights, statistics and rollout settings).
    pub foresight_sha256: String,
    /// Content hash of the dataset (`oflow_data::DatasetIdentity`).
    pub dataset_sha256: String,
    /// Identity digest of the encoder that made the latents.
    pub encoder_digest: String,
    /// Storage precision of the latents the rollouts started from.
    pub latent_dtype: LatentDtype,
    /// Frames of history each rollout starts from.
    pub history_frames: usize,
    /// Control steps between them.
    pub history_stride: usize,
    /// `[train] seed`: the rollout noise of batch k is drawn from (seed, k).
    pub seed: u64,
    /// Frames per batch (the noise is drawn per batch).
    pub batch: usize,
}

impl RolloutKey {
    /// The key of the rollouts `train_policy` would compute for `spec` on `data`.
    fn of(spec: &PolicySpec, seed: u64, data: &PolicyData, frozen: &Frozen) -> Self {
        let m = data.cache().manifest();
        Self {
            foresight_sha256: frozen.foresight_sha256().unwrap_or_default().to_string(),
            dataset_sha256: m.dataset.sha256.clone(),
            encoder_digest: m.encoder_digest.clone(),
            latent_dtype: m.dtype,
            history_frames: spec.history_frames(),
            history_stride: spec.history_stride(),
            seed,
            batch: PRECOMPUTE_BATCH,
        }
    }

    fn fields(&self) -> Vec<(&'static str, String)> {
        vec![
            ("oflow.foresight_sha256", self.foresight_sha256.clone()),
            ("oflow.dataset_sha256", self.dataset_sha256.clone()),
            ("oflow.encoder_digest", self.encoder_digest.clone()),
            (
                "oflow.latent_dtype",
                self.latent_dtype.safetensors_name().to_string(),
            ),
            ("oflow.history_frames", self.history_frames.to_string()),
            ("oflow.history_stride", self.history_stride.to_string()),
            ("oflow.seed", self.seed.to_string()),
            ("oflow.batch", self.batch.to_string()),
        ]
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        let mut m: BTreeMap<String, String> = self
            .fields()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        m.insert("oflow.kind".into(), ROLLOUTS_KIND.into());
        m
    }
}

/// One batch's predicted frames, flattened, with the batch's index.
type RolledBatch = (usize, Vec<f32>);

/// What [`write_rollouts`] wrote.
#[derive(Debug, Clone)]
pub struct RolloutsSummary {
    /// The file.
    pub path: PathBuf,
    /// Training frames rolled out.
    pub frames: usize,
    /// Predicted frames per training frame (M).
    pub predicted: usize,
    /// Threads used.
    pub threads: usize,
}

/// Roll the foresight out from every training frame of `data`, as `train_policy` would for
/// `config` (`[policy]` must be `oflow` or `no-oa`; its `[train] seed` seeds the noise), on
/// `threads` threads, and write the predicted frames to `out`. The file appears only when it
/// is complete (written beside it, then renamed), so a failure leaves an earlier one as it
/// was. `progress` is called with the frames done so far.
pub fn write_rollouts(
    config: &PolicyTrainConfig,
    data: &PolicyData,
    frozen: &Frozen,
    out: &Path,
    device: &Device,
    threads: usize,
    progress: impl Fn(usize) + Sync,
) -> Result<RolloutsSummary, TrainError> {
    // The rollouts read latents only: ψ, the stand-in's or GR00T's backbone's, is not needed.
    let template = crate::stage2::PolicyTemplate {
        backbone: None,
        ..config.policy.clone()
    };
    let spec = resolve_spec(&template, frozen, data)?;
    let conditioner = rollout_conditioner(&spec, frozen, device)?;
    let key = RolloutKey::of(&spec, config.train.seed, data, frozen);
    let n = data.len();
    let batches = n.div_ceil(PRECOMPUTE_BATCH);
    let threads = threads.clamp(1, batches.max(1));
    let done = AtomicUsize::new(0);
    // Thread t rolls out batches t, t + threads, …; the noise of a batch depends on its index
    // only, so the split changes nothing in the result.
    let parts: Vec<Result<Vec<RolledBatch>, TrainError>> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|t| {
                let conditioner = conditioner.clone();
                let (done, progress) = (&done, &progress);
                scope.spawn(move || {
                    let mut mine = Vec::new();
                    for k in (t..batches).step_by(threads) {
                        let picks: Vec<usize> =
                            (k * PRECOMPUTE_BATCH..((k + 1) * PRECOMPUTE_BATCH).min(n)).collect();
                        let predicted = roll_out(&conditioner, data, &picks, key.seed, k, device)?;
                        mine.push((k, tensor_values(predicted)));
                        progress(done.fetch_add(picks.len(), Ordering::Relaxed) + picks.len());
                    }
                    Ok(mine)
                })
            })
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().expect("a rollout thread panicked"))
            .collect()
    });
    let mut by_batch: Vec<Option<Vec<f32>>> = vec![None; batches];
    for part in parts {
        for (k, values) in part? {
            by_batch[k] = Some(values);
        }
    }
    let foresight = conditioner
        .foresight()
        .expect("checked by rollout_conditioner");
    let predicted = foresight.rollout().frames;
    let m = data.cache().manifest();
    let shape = [n, predicted, m.grid[0] * m.grid[1], m.dim];
    let partial = partial_path(out);
    let write = || -> Result<(), TrainError> {
        let mut writer = ShardWriter::create(
            &partial,
            ROLLOUTS_TENSOR,
            &shape,
            LatentDtype::F32,
            &key.metadata(),
        )?;
        for values in by_batch.iter().flatten() {
            writer.push(values)?;
        }
        writer.finish()?;
        std::fs::rename(&partial, out).map_err(|e| TrainError::Io {
            path: out.to_path_buf(),
            message: format!("renaming {} to it: {e}", partial.display()),
        })
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&partial);
        return Err(e);
    }
    Ok(RolloutsSummary {
        path: out.to_path_buf(),
        frames: n,
        predicted,
        threads,
    })
}

/// A rollouts file opened for one training run: checked against what the run would compute.
pub(crate) struct RolloutsFile {
    reader: ShardReader,
    shape: [usize; 4],
}

impl RolloutsFile {
    /// Open `path` for a run of `spec` with `seed` on `data`, refusing a file made from
    /// another foresight, dataset, encoder, history or seed, or of the wrong shape.
    pub(crate) fn open(
        path: &Path,
        spec: &PolicySpec,
        seed: u64,
        data: &PolicyData,
        frozen: &Frozen,
    ) -> Result<Self, TrainError> {
        let bad = |m: String| {
            TrainError::Config(format!(
                "--rollouts {}: {m}; write them for this run with `oflow precompute-rollouts` (same config, foresight and data)",
                path.display()
            ))
        };
        if !spec.variant.uses_foresight() {
            return Err(TrainError::Config(format!(
                "--rollouts {}: variant '{}' reads no foresight rollout (only oflow and no-oa do)",
                path.display(),
                spec.variant.name()
            )));
        }
        let reader = ShardReader::open(path, ROLLOUTS_TENSOR)?;
        let meta = reader.metadata();
        let kind = meta.get("oflow.kind").map_or("", String::as_str);
        if kind != ROLLOUTS_KIND {
            return Err(bad(format!(
                "oflow.kind is '{kind}', expected '{ROLLOUTS_KIND}'"
            )));
        }
        let expected = RolloutKey::of(spec, seed, data, frozen);
        for (field, want) in expected.fields() {
            let got = meta.get(field).map_or("(missing)", String::as_str);
            if got != want {
                return Err(bad(format!("{field} is {got}, this run needs {want}")));
            }
        }
        let m = data.cache().manifest();
        let predicted = frozen
            .foresight
            .as_ref()
            .map_or(0, |f| f.objects.rollout().frames);
        let want = [data.len(), predicted, m.grid[0] * m.grid[1], m.dim];
        if reader.shape() != want || reader.dtype() != LatentDtype::F32 {
            return Err(bad(format!(
                "tensor '{ROLLOUTS_TENSOR}' is {:?} {:?}, this run needs {want:?} F32 (frames, predicted frames, tokens, channels)",
                reader.shape(),
                reader.dtype()
            )));
        }
        Ok(Self {
            reader,
            shape: want,
        })
    }

    /// The predicted frames of samples `first..first + count`.
    ///
    /// # Shapes
    /// → `[count, M, L, C]`.
    pub(crate) fn read(
        &mut self,
        first: usize,
        count: usize,
        device: &Device,
    ) -> Result<Tensor<4>, TrainError> {
        let mut values = Vec::with_capacity(count * self.shape[1..].iter().product::<usize>());
        self.reader.read_rows(first, count, &mut values)?;
        let [_, m, l, c] = self.shape;
        Ok(Tensor::from_data(
            TensorData::new(values, [count, m, l, c]),
            device,
        ))
    }
}

/// The predicted frames of the training frames `picks` (batch `k` of the precomputation).
pub(crate) fn roll_out(
    conditioner: &Conditioner,
    data: &PolicyData,
    picks: &[usize],
    seed: u64,
    k: usize,
    device: &Device,
) -> Result<Tensor<4>, TrainError> {
    let (history, mut noise) = precompute_batch(conditioner, data, picks, seed, k, device)?;
    let foresight = conditioner
        .foresight()
        .expect("a variant that rolls the foresight out");
    Ok(foresight.rollout_history(history, &mut noise)?)
}

fn rollout_conditioner(
    spec: &PolicySpec,
    frozen: &Frozen,
    device: &Device,
) -> Result<Conditioner, TrainError> {
    let objects = match (&frozen.foresight, spec.variant.uses_foresight()) {
        (Some(f), true) => f.objects.clone(),
        _ => {
            return Err(TrainError::Config(format!(
                "variant '{}' reads no foresight rollout: rollouts are written for oflow or no-oa (set [policy] variant or pass --variant)",
                spec.variant.name()
            )));
        }
    };
    Ok(Conditioner::new(spec, Some(objects), device)?)
}

fn tensor_values(t: Tensor<4>) -> Vec<f32> {
    t.into_data()
        .try_to_vec()
        .expect("float tensors read back as f32")
}

fn partial_path(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    out.with_file_name(name)
}

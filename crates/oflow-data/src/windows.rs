//! Training windows: frame tubes for stage I and (frame, action chunk) pairs for stage II.

use crate::error::DataError;
use crate::reader::VectorColumn;

/// A tube of `frames` frames at `stride`, starting at `start` in episode position `episode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TubeIndex {
    /// Episode position in the dataset.
    pub episode: usize,
    /// First frame.
    pub start: usize,
}

impl TubeIndex {
    /// The frame indices of the tube.
    pub fn frames(&self, frames: usize, stride: usize) -> impl Iterator<Item = usize> {
        let start = self.start;
        (0..frames).map(move |k| start + k * stride)
    }
}

/// Every tube of `frames` frames at `stride` that fits inside an episode. Fails, saying how
/// many episodes are long enough, when none is.
pub fn tube_samples(
    lengths: &[usize],
    frames: usize,
    stride: usize,
) -> Result<Vec<TubeIndex>, DataError> {
    if frames == 0 || stride == 0 {
        return Err(DataError::Invalid(format!(
            "tube of {frames} frames at stride {stride}: both must be at least 1"
        )));
    }
    let span = (frames - 1) * stride + 1;
    let mut out = Vec::new();
    for (episode, &len) in lengths.iter().enumerate() {
        if len >= span {
            out.extend((0..=len - span).map(|start| TubeIndex { episode, start }));
        }
    }
    if out.is_empty() {
        let longest = lengths.iter().copied().max().unwrap_or(0);
        return Err(DataError::Invalid(format!(
            "no episode is long enough for tubes of {frames} frames at stride {stride} \
             (needs {span} frames; 0 of {} episodes usable, the longest has {longest})",
            lengths.len()
        )));
    }
    Ok(out)
}

/// How many episodes can supply at least one tube.
pub fn usable_episodes(lengths: &[usize], frames: usize, stride: usize) -> usize {
    let span = (frames.max(1) - 1) * stride + 1;
    lengths.iter().filter(|&&l| l >= span).count()
}

/// A stage II sample: the observation frame whose action chunk is predicted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkIndex {
    /// Episode position in the dataset.
    pub episode: usize,
    /// Observation frame.
    pub frame: usize,
}

/// Every frame of every episode.
pub fn chunk_samples(lengths: &[usize]) -> Vec<ChunkIndex> {
    lengths
        .iter()
        .enumerate()
        .flat_map(|(episode, &len)| (0..len).map(move |frame| ChunkIndex { episode, frame }))
        .collect()
}

/// `horizon` actions starting at a frame; past the episode end the last action repeats and
/// the mask is false.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    /// Actions per chunk.
    pub horizon: usize,
    /// Values per action.
    pub dim: usize,
    /// `horizon * dim` values.
    pub actions: Vec<f32>,
    /// Whether each step is a real action (true) or padding (false).
    pub mask: Vec<bool>,
}

/// The chunk of `horizon` actions from `frame`.
pub fn action_chunk(actions: &VectorColumn, frame: usize, horizon: usize) -> ActionChunk {
    let len = actions.len();
    let mut values = Vec::with_capacity(horizon * actions.dim);
    let mut mask = Vec::with_capacity(horizon);
    for k in 0..horizon {
        let t = frame + k;
        let real = t < len;
        values.extend_from_slice(actions.row(t.min(len.saturating_sub(1))));
        mask.push(real);
    }
    ActionChunk {
        horizon,
        dim: actions.dim,
        actions: values,
        mask,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tubes_fit_inside_episodes_and_short_episodes_are_reported() {
        let tubes = tube_samples(&[10, 3, 7], 3, 3).unwrap();
        // Span 7: episode 0 has starts 0..=3, episode 2 has start 0.
        assert_eq!(tubes.len(), 5);
        assert!(tubes.iter().all(|t| t.episode != 1));
        let last: Vec<usize> = tubes[3].frames(3, 3).collect();
        assert_eq!(last, vec![3, 6, 9]);
        assert_eq!(usable_episodes(&[10, 3, 7], 3, 3), 2);
        let err = tube_samples(&[4, 5], 10, 4).unwrap_err().to_string();
        assert!(
            err.contains("needs 37 frames") && err.contains("longest has 5"),
            "{err}"
        );
    }

    #[test]
    fn chunks_pad_with_the_last_action_and_mask_it() {
        let actions = VectorColumn {
            dim: 2,
            data: vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5],
        };
        let chunk = action_chunk(&actions, 1, 4);
        assert_eq!(chunk.actions, vec![1.0, 1.5, 2.0, 2.5, 2.0, 2.5, 2.0, 2.5]);
        assert_eq!(chunk.mask, vec![true, true, false, false]);
        assert_eq!(chunk_samples(&[2, 1]).len(), 3);
    }
}

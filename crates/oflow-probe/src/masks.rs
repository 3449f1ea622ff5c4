//! Object masks against K-means clusters of patch latents: does one cluster of a frame's
//! patches cover the task's object? For one frame, each patch's cluster is painted over the
//! patch's pixels and compared with the object's pixel mask as intersection over union (IoU);
//! the frame's score is the best cluster's. Beside it, the best IoU that *any* set of whole
//! patches reaches (the patch grid's ceiling): an object smaller than a patch cannot reach
//! IoU 0.5 whatever the encoder, and the ceiling says so.
//!
//! What it does not do: cluster (`oflow-factorization` does), render masks (the simulator
//! does) or encode images.
//!
//! # Example
//!
//! ```
//! use oflow_probe::masks::{best_cluster_iou, patch_ceiling_iou};
//!
//! // A 4×4 view of 2×2 patches of 2×2 pixels; the object fills the top-left patch.
//! let mut mask = vec![false; 16];
//! for (y, x) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
//!     mask[y * 4 + x] = true;
//! }
//! let best = best_cluster_iou(&[1, 0, 0, 0], [2, 2], &mask, [4, 4]).unwrap().unwrap();
//! assert_eq!((best.cluster, best.iou), (1, 1.0));
//! assert_eq!(patch_ceiling_iou([2, 2], &mask, [4, 4]).unwrap(), Some(1.0));
//! ```

use serde::Serialize;

use crate::ProbeError;

/// The cluster of one frame that overlaps its mask best.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClusterOverlap {
    /// The cluster's index (as in the assignments).
    pub cluster: usize,
    /// Its IoU with the mask, in [0, 1].
    pub iou: f64,
}

/// Pixels per patch along each axis, or an error naming the sizes that do not divide.
fn patch_shape(
    grid: [usize; 2],
    view: [usize; 2],
    mask_len: usize,
) -> Result<[usize; 2], ProbeError> {
    let [rows, cols] = grid;
    let [height, width] = view;
    if rows == 0 || cols == 0 || !height.is_multiple_of(rows) || !width.is_multiple_of(cols) {
        return Err(ProbeError::Shape(format!(
            "a {height}x{width} view does not split into a {rows}x{cols} patch grid: expected the view's sides to be multiples of the grid's"
        )));
    }
    if mask_len != height * width {
        return Err(ProbeError::Shape(format!(
            "the mask has {mask_len} pixels, the {height}x{width} view has {}",
            height * width
        )));
    }
    Ok([height / rows, width / cols])
}

/// Object pixels inside each patch, row-major over the grid, and the patch's pixel shape.
fn covered_per_patch(
    grid: [usize; 2],
    mask: &[bool],
    view: [usize; 2],
) -> Result<(Vec<usize>, [usize; 2]), ProbeError> {
    let [ph, pw] = patch_shape(grid, view, mask.len())?;
    let mut covered = vec![0usize; grid[0] * grid[1]];
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        let (y, x) = (i / view[1], i % view[1]);
        covered[(y / ph) * grid[1] + x / pw] += 1;
    }
    Ok((covered, [ph, pw]))
}

/// The cluster whose patches overlap `mask` best, and that overlap's IoU; `None` when the
/// mask is empty (the object is hidden or gone).
///
/// # Shapes
/// `assignments`: `[rows · cols]`, the cluster of each patch, row-major; `mask`:
/// `[height · width]`, row-major, with `height` and `width` multiples of `rows` and `cols`.
pub fn best_cluster_iou(
    assignments: &[usize],
    grid: [usize; 2],
    mask: &[bool],
    view: [usize; 2],
) -> Result<Option<ClusterOverlap>, ProbeError> {
    if assignments.len() != grid[0] * grid[1] {
        return Err(ProbeError::Shape(format!(
            "{} cluster assignments for a {}x{} patch grid, expected {}",
            assignments.len(),
            grid[0],
            grid[1],
            grid[0] * grid[1]
        )));
    }
    let (covered, [ph, pw]) = covered_per_patch(grid, mask, view)?;
    let object: usize = covered.iter().sum();
    if object == 0 {
        return Ok(None);
    }
    let clusters = assignments.iter().max().map_or(0, |m| m + 1);
    let (mut inter, mut area) = (vec![0usize; clusters], vec![0usize; clusters]);
    for (&c, &n) in assignments.iter().zip(&covered) {
        inter[c] += n;
        area[c] += ph * pw;
    }
    let best = (0..clusters)
        .filter(|&c| area[c] > 0)
        .map(|c| ClusterOverlap {
            cluster: c,
            iou: inter[c] as f64 / (area[c] + object - inter[c]) as f64,
        })
        // The first of equal IoUs: deterministic.
        .fold(None::<ClusterOverlap>, |best, o| match best {
            Some(b) if b.iou >= o.iou => Some(b),
            _ => Some(o),
        });
    Ok(best)
}

/// The best IoU with `mask` that any union of whole patches reaches; `None` for an empty
/// mask. All patches have one area, so the best union is the patches taken in order of how
/// much of the object they hold, cut where the IoU peaks.
pub fn patch_ceiling_iou(
    grid: [usize; 2],
    mask: &[bool],
    view: [usize; 2],
) -> Result<Option<f64>, ProbeError> {
    let (mut covered, [ph, pw]) = covered_per_patch(grid, mask, view)?;
    let object: usize = covered.iter().sum();
    if object == 0 {
        return Ok(None);
    }
    covered.sort_unstable_by(|a, b| b.cmp(a));
    let (mut inter, mut best) = (0usize, 0.0f64);
    for (taken, n) in covered.iter().take_while(|&&n| n > 0).enumerate() {
        inter += n;
        let area = (taken + 1) * ph * pw;
        best = best.max(inter as f64 / (area + object - inter) as f64);
    }
    Ok(Some(best))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `side`×`side` mask with the pixels of `rect` (x0, y0, x1, y1, exclusive) set.
    fn rect_mask(side: usize, rect: [usize; 4]) -> Vec<bool> {
        let [x0, y0, x1, y1] = rect;
        (0..side * side)
            .map(|i| (x0..x1).contains(&(i % side)) && (y0..y1).contains(&(i / side)))
            .collect()
    }

    #[test]
    fn iou_matches_hand_counts() {
        // 8×8 view, 2×2 grid of 4×4 patches. The object is the 4×2 strip x 2..6, y 0..2:
        // 4 pixels in patch 0, 4 in patch 1.
        let mask = rect_mask(8, [2, 0, 6, 2]);
        // Patches 0 and 1 in cluster 0: intersection 8, union 32 → 0.25.
        let o = best_cluster_iou(&[0, 0, 1, 1], [2, 2], &mask, [8, 8])
            .unwrap()
            .unwrap();
        assert_eq!((o.cluster, o.iou), (0, 0.25));
        // Patch 0 alone in cluster 2: 4 / (16 + 8 − 4) = 0.2; cluster 1 (patch 1 and 3):
        // 4 / (32 + 8 − 4) = 1/9; the best is cluster 2.
        let o = best_cluster_iou(&[2, 1, 0, 1], [2, 2], &mask, [8, 8])
            .unwrap()
            .unwrap();
        assert_eq!((o.cluster, o.iou), (2, 0.2));
        // The patch ceiling: one patch 0.2, both 8 / 32 = 0.25.
        assert_eq!(
            patch_ceiling_iou([2, 2], &mask, [8, 8]).unwrap(),
            Some(0.25)
        );
    }

    #[test]
    fn an_object_smaller_than_a_patch_has_a_ceiling_below_one_half() {
        // A 3×3 object inside one 4×4 patch: 9 / 16.
        let mask = rect_mask(8, [0, 0, 3, 3]);
        assert_eq!(
            patch_ceiling_iou([2, 2], &mask, [8, 8]).unwrap(),
            Some(9.0 / 16.0)
        );
        // A 2×2 object across the grid's center, one pixel in each patch: 1 / 19 for one
        // patch, 2 / 34 for two, 3 / 49 for three, 4 / 64 for all four, the best.
        let mask = rect_mask(8, [3, 3, 5, 5]);
        assert_eq!(
            patch_ceiling_iou([2, 2], &mask, [8, 8]).unwrap(),
            Some(1.0 / 16.0)
        );
    }

    #[test]
    fn empty_masks_and_bad_shapes() {
        let empty = vec![false; 64];
        assert_eq!(
            best_cluster_iou(&[0, 1, 0, 1], [2, 2], &empty, [8, 8]).unwrap(),
            None
        );
        assert_eq!(patch_ceiling_iou([2, 2], &empty, [8, 8]).unwrap(), None);
        let err = best_cluster_iou(&[0, 1, 0], [2, 2], &empty, [8, 8])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("3 cluster assignments") && err.contains("expected 4"),
            "{err}"
        );
        let err = patch_ceiling_iou([3, 3], &empty, [8, 8])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("8x8 view") && err.contains("3x3 patch grid"),
            "{err}"
        );
        let err = patch_ceiling_iou([2, 2], &empty[..60], [8, 8])
            .unwrap_err()
            .to_string();
        assert!(err.contains("60 pixels"), "{err}");
    }
}

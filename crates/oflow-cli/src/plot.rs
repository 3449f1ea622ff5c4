//! Training-curve PNGs from `metrics.jsonl`.

use std::path::Path;

use anyhow::{Context, Result};
use oflow_viz::{LinePlot, Series};

/// Plot the loss of every line of `metrics` (raw and exponentially smoothed) to `out`.
pub fn loss_curve(metrics: &Path, out: &Path) -> Result<()> {
    loss_curve_titled(
        metrics,
        out,
        "stage I: foresight training loss",
        "velocity MSE",
    )
}

/// [`loss_curve`] with a title and a y-axis label.
pub fn loss_curve_titled(metrics: &Path, out: &Path, title: &str, y_label: &str) -> Result<()> {
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("reading {}", metrics.display()))?;
    let mut raw = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{}: line {}", metrics.display(), i + 1))?;
        if let (Some(step), Some(loss)) = (v["step"].as_f64(), v["loss"].as_f64()) {
            raw.push((step, loss));
        }
    }
    let mut smooth = Vec::with_capacity(raw.len());
    let mut ema = None;
    for &(s, l) in &raw {
        let e = match ema {
            None => l,
            Some(prev) => 0.95 * prev + 0.05 * l,
        };
        ema = Some(e);
        smooth.push((s, e));
    }
    let plot = LinePlot {
        title: title.into(),
        x_label: "optimizer step".into(),
        y_label: y_label.into(),
        log_y: true,
        series: vec![
            Series {
                name: "per step".into(),
                color: [170, 190, 230],
                points: raw,
            },
            Series {
                name: "EMA 0.95".into(),
                color: [20, 60, 170],
                points: smooth,
            },
        ],
    };
    let png = plot.render(720, 420).to_png()?;
    oflow_core::artifact::write_atomic(out, &png)?;
    Ok(())
}

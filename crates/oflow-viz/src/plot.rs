//! Line plots for training curves and grouped bar charts with interval whiskers for success
//! rates: axes, tick labels, a title and a legend drawn with an 8×8 bitmap font, optional
//! log-scale y axis. Enough for a figure a person can read; not a general plotting library.

use font8x8::UnicodeFonts;

use crate::Image;

/// One named curve.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Line color.
    pub color: [u8; 3],
    /// `(x, y)` points in drawing order.
    pub points: Vec<(f64, f64)>,
}

/// A plot description.
#[derive(Debug, Clone)]
pub struct LinePlot {
    /// Title above the axes.
    pub title: String,
    /// Label under the x axis.
    pub x_label: String,
    /// Label of the y axis (drawn above it).
    pub y_label: String,
    /// Logarithmic y axis (non-positive values are dropped).
    pub log_y: bool,
    /// The curves.
    pub series: Vec<Series>,
}

const INK: [u8; 3] = [40, 40, 40];
const GRID: [u8; 3] = [225, 225, 225];

/// Draw `text` with its top-left corner at (x, y), each font pixel `scale`² screen pixels.
pub fn draw_text(image: &mut Image, x: usize, y: usize, text: &str, color: [u8; 3], scale: usize) {
    for (i, ch) in text.chars().enumerate() {
        let Some(glyph) = font8x8::BASIC_FONTS.get(ch) else {
            continue;
        };
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits & (1 << col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            put(
                                image,
                                x + (i * 8 + col) * scale + dx,
                                y + row * scale + dy,
                                color,
                            );
                        }
                    }
                }
            }
        }
    }
}

fn put(image: &mut Image, x: usize, y: usize, color: [u8; 3]) {
    if x < image.width && y < image.height {
        let p = (y * image.width + x) * 3;
        image.rgb[p..p + 3].copy_from_slice(&color);
    }
}

fn line(image: &mut Image, (x0, y0): (f64, f64), (x1, y1): (f64, f64), color: [u8; 3]) {
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        if x >= 0.0 && y >= 0.0 {
            put(image, x.round() as usize, y.round() as usize, color);
        }
    }
}

/// Short tick label: 3 significant digits, exponent form for very small or large values.
/// Values up to a million (optimizer steps, frames) are written in full: "4.8e4" and "4.9e4"
/// would label several ticks of a fine-tune at step 48,000 alike.
pub fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-2..1e6).contains(&a) {
        format!("{v:.1e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

impl LinePlot {
    /// Render to a `width × height` image (white background).
    pub fn render(&self, width: usize, height: usize) -> Image {
        let mut image = Image::filled(width, height, [255, 255, 255]);
        let (left, right, top, bottom) = (80usize, 20usize, 40usize, 50usize);
        let (pw, ph) = (
            width.saturating_sub(left + right).max(1),
            height.saturating_sub(top + bottom).max(1),
        );
        let ty = |y: f64| if self.log_y { y.log10() } else { y };
        let points: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log_y || *y > 0.0))
            .collect();
        draw_text(&mut image, left, 12, &self.title, INK, 2);
        if points.is_empty() {
            draw_text(&mut image, left, top + ph / 2, "no data", INK, 1);
            return image;
        }
        let (mut x0, mut x1) = points
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (mut y0, mut y1) = points.iter().fold((f64::MAX, f64::MIN), |(a, b), p| {
            (a.min(ty(p.1)), b.max(ty(p.1)))
        });
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        if y1 <= y0 {
            y0 -= 0.5;
            y1 += 0.5;
        }
        let pad = (y1 - y0) * 0.05;
        (y0, y1) = (y0 - pad, y1 + pad);
        x0 = x0.min(x1);
        let sx = |x: f64| left as f64 + (x - x0) / (x1 - x0) * pw as f64;
        let sy = |y: f64| top as f64 + (1.0 - (ty(y) - y0) / (y1 - y0)) * ph as f64;
        // Grid and tick labels: 5 horizontal, 5 vertical.
        for k in 0..=4 {
            let fy = y0 + (y1 - y0) * k as f64 / 4.0;
            let py = top as f64 + (1.0 - k as f64 / 4.0) * ph as f64;
            line(
                &mut image,
                (left as f64, py),
                ((left + pw) as f64, py),
                GRID,
            );
            let value = if self.log_y { 10f64.powf(fy) } else { fy };
            let label = tick_label(value);
            draw_text(
                &mut image,
                left.saturating_sub(8 * label.len() + 6),
                py as usize - 4,
                &label,
                INK,
                1,
            );
            let fx = x0 + (x1 - x0) * k as f64 / 4.0;
            let px = left as f64 + k as f64 / 4.0 * pw as f64;
            line(&mut image, (px, top as f64), (px, (top + ph) as f64), GRID);
            let label = tick_label(fx);
            draw_text(
                &mut image,
                (px as usize).saturating_sub(4 * label.len()),
                top + ph + 6,
                &label,
                INK,
                1,
            );
        }
        line(
            &mut image,
            (left as f64, top as f64),
            (left as f64, (top + ph) as f64),
            INK,
        );
        line(
            &mut image,
            (left as f64, (top + ph) as f64),
            ((left + pw) as f64, (top + ph) as f64),
            INK,
        );
        for s in &self.series {
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log_y || *y > 0.0))
                .collect();
            for w in pts.windows(2) {
                line(
                    &mut image,
                    (sx(w[0].0), sy(w[0].1)),
                    (sx(w[1].0), sy(w[1].1)),
                    s.color,
                );
            }
            if pts.len() == 1 {
                put(
                    &mut image,
                    sx(pts[0].0) as usize,
                    sy(pts[0].1) as usize,
                    s.color,
                );
            }
        }
        let x_label = &self.x_label;
        draw_text(
            &mut image,
            left + pw / 2 - 4 * x_label.len().min(pw / 8),
            height - 18,
            x_label,
            INK,
            1,
        );
        let y_label = if self.log_y {
            format!("{} (log)", self.y_label)
        } else {
            self.y_label.clone()
        };
        draw_text(&mut image, 4, top.saturating_sub(14), &y_label, INK, 1);
        // Legend, top right.
        for (i, s) in self.series.iter().enumerate() {
            let y = top + 8 + i * 12;
            let x = (left + pw).saturating_sub(8 * s.name.len() + 24);
            line(
                &mut image,
                (x as f64, y as f64 + 3.0),
                (x as f64 + 14.0, y as f64 + 3.0),
                s.color,
            );
            draw_text(&mut image, x + 18, y, &s.name, INK, 1);
        }
        image
    }
}

/// One bar of a [`BarChart`] group: a value in [0, 1] and its interval.
#[derive(Debug, Clone, Copy)]
pub struct Bar {
    /// Height (e.g. a success rate).
    pub value: f64,
    /// Lower and upper end of the whisker (e.g. a 95 % interval).
    pub interval: (f64, f64),
}

/// Grouped bars on a [0, 1] axis: one group per category (task), one colored bar per series
/// (variant) in each group.
#[derive(Debug, Clone)]
pub struct BarChart {
    /// Title above the axes.
    pub title: String,
    /// Label of the y axis.
    pub y_label: String,
    /// Group labels under the x axis.
    pub groups: Vec<String>,
    /// Series names and colors (legend order).
    pub series: Vec<(String, [u8; 3])>,
    /// `bars[g][s]`: group `g`, series `s` (missing bars are skipped).
    pub bars: Vec<Vec<Option<Bar>>>,
}

impl BarChart {
    /// Render to a `width × height` image (white background).
    pub fn render(&self, width: usize, height: usize) -> Image {
        let mut image = Image::filled(width, height, [255, 255, 255]);
        let (left, right, top, bottom) = (60usize, 20usize, 40usize, 40usize);
        let pw = width.saturating_sub(left + right).max(1);
        let ph = height.saturating_sub(top + bottom).max(1);
        draw_text(&mut image, left, 12, &self.title, INK, 2);
        let sy = |v: f64| top as f64 + (1.0 - v.clamp(0.0, 1.0)) * ph as f64;
        for k in 0..=4 {
            let v = k as f64 / 4.0;
            line(
                &mut image,
                (left as f64, sy(v)),
                ((left + pw) as f64, sy(v)),
                GRID,
            );
            let label = format!("{:.0}%", v * 100.0);
            draw_text(
                &mut image,
                left.saturating_sub(8 * label.len() + 6),
                sy(v) as usize - 4,
                &label,
                INK,
                1,
            );
        }
        let groups = self.groups.len().max(1);
        let group_w = pw as f64 / groups as f64;
        let n = self.series.len().max(1);
        let bar_w = group_w * 0.8 / n as f64;
        for (g, name) in self.groups.iter().enumerate() {
            let x0 = left as f64 + g as f64 * group_w + group_w * 0.1;
            for (s, (_, color)) in self.series.iter().enumerate() {
                let Some(Some(bar)) = self.bars.get(g).and_then(|b| b.get(s)) else {
                    continue;
                };
                let (bx0, bx1) = (x0 + s as f64 * bar_w, x0 + (s as f64 + 0.85) * bar_w);
                let (y_top, y_base) = (sy(bar.value), sy(0.0));
                for x in bx0.round() as usize..bx1.round() as usize {
                    for y in y_top.round() as usize..y_base.round() as usize {
                        put(&mut image, x, y, *color);
                    }
                }
                let mid = (bx0 + bx1) / 2.0;
                let (lo, hi) = (sy(bar.interval.0), sy(bar.interval.1));
                line(&mut image, (mid, lo), (mid, hi), INK);
                line(&mut image, (mid - 3.0, lo), (mid + 3.0, lo), INK);
                line(&mut image, (mid - 3.0, hi), (mid + 3.0, hi), INK);
            }
            let label: String = name.chars().take((group_w / 8.0) as usize).collect();
            let cx = left as f64 + (g as f64 + 0.5) * group_w;
            draw_text(
                &mut image,
                (cx as usize).saturating_sub(4 * label.len()),
                top + ph + 8,
                &label,
                INK,
                1,
            );
        }
        line(
            &mut image,
            (left as f64, top as f64),
            (left as f64, sy(0.0)),
            INK,
        );
        line(
            &mut image,
            (left as f64, sy(0.0)),
            ((left + pw) as f64, sy(0.0)),
            INK,
        );
        draw_text(&mut image, 4, top.saturating_sub(14), &self.y_label, INK, 1);
        let mut x = left + 8;
        for (name, color) in &self.series {
            for dx in 0..10 {
                for dy in 0..8 {
                    put(&mut image, x + dx, height - 14 + dy, *color);
                }
            }
            draw_text(&mut image, x + 14, height - 14, name, INK, 1);
            x += 14 + 8 * name.len() + 16;
        }
        image
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_and_text_land_on_the_canvas() {
        let plot = LinePlot {
            title: "loss".into(),
            x_label: "step".into(),
            y_label: "loss".into(),
            log_y: true,
            series: vec![Series {
                name: "train".into(),
                color: [200, 0, 0],
                points: (1..100).map(|i| (i as f64, 1.0 / i as f64)).collect(),
            }],
        };
        let image = plot.render(400, 300);
        let red = image
            .rgb
            .chunks_exact(3)
            .filter(|p| *p == [200, 0, 0])
            .count();
        let ink = image.rgb.chunks_exact(3).filter(|p| *p == INK).count();
        assert!(red > 300, "the curve is drawn ({red} px)");
        assert!(ink > 500, "axes and labels are drawn ({ink} px)");
        assert_eq!(tick_label(0.000123), "1.2e-4");
        assert_eq!(tick_label(12.345), "12.35");
        assert_eq!(tick_label(48_750.0), "48750");
        assert_eq!(tick_label(2.5e6), "2.5e6");
        // Empty input still renders a readable image.
        let empty = LinePlot {
            series: vec![],
            ..plot
        };
        assert_eq!(empty.render(200, 100).width, 200);
    }

    #[test]
    fn bars_are_as_tall_as_their_values() {
        let chart = BarChart {
            title: "success".into(),
            y_label: "success".into(),
            groups: vec!["reach".into(), "push".into()],
            series: vec![("a".into(), [200, 0, 0]), ("b".into(), [0, 0, 200])],
            bars: vec![
                vec![
                    Some(Bar {
                        value: 1.0,
                        interval: (0.9, 1.0),
                    }),
                    Some(Bar {
                        value: 0.25,
                        interval: (0.1, 0.4),
                    }),
                ],
                vec![
                    None,
                    Some(Bar {
                        value: 0.5,
                        interval: (0.4, 0.6),
                    }),
                ],
            ],
        };
        let image = chart.render(400, 300);
        let count = |c: [u8; 3]| image.rgb.chunks_exact(3).filter(|p| *p == c).count();
        // Series a: one full bar (plus its legend swatch); b: a quarter and a half bar.
        let (red, blue) = (count([200, 0, 0]), count([0, 0, 200]));
        assert!(red > 0 && blue > 0);
        let ratio = (blue - 80) as f64 / (red - 80) as f64;
        assert!((ratio - 0.75).abs() < 0.1, "{red} {blue} {ratio}");
    }
}

//! Software rendering of the table, top-down, with tiny-skia.
//!
//! The background (floor, table, texture) is shaded per pixel through the inverse camera
//! transform; objects are anti-aliased vector shapes. Moving objects leave a short motion
//! streak and the belt carries chevrons whose direction and spacing encode its velocity, so a
//! single frame shows how the scene moves (the policy is stateless). Light and sensor noise
//! are applied to the finished RGB frame.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tiny_skia::{FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

use crate::perturb::{Texture, ViewParams};
use crate::scene::{GRIPPER_RADIUS, MARKER_RADIUS, ObjectShape, SceneSpec};

/// An RGB8 image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width * 3` bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// The pixel at (x, y).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * self.width + x) * 3) as usize;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
}

/// What the renderer needs of the dynamic state.
pub(crate) struct Frame<'a> {
    pub scene: &'a SceneSpec,
    pub view: &'a ViewParams,
    pub gripper_pos: [f32; 2],
    pub opening: f32,
    /// Per object: position, velocity, visible.
    pub objects: Vec<([f32; 2], [f32; 2], bool)>,
    pub belt_travel: f32,
    /// Seed for this frame's sensor noise.
    pub noise_seed: u64,
}

const FLOOR: [u8; 3] = [45, 45, 52];

fn paint(rgb: [u8; 3], alpha: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(rgb[0], rgb[1], rgb[2], alpha);
    p.anti_alias = true;
    p
}

fn darker(rgb: [u8; 3], f: f32) -> [u8; 3] {
    rgb.map(|c| (c as f32 * f) as u8)
}

fn world_transform(size: f32, view: &ViewParams) -> Transform {
    let c = size / 2.0;
    Transform::from_row(size, 0.0, 0.0, -size, 0.0, size)
        .post_translate(-c, -c)
        .post_scale(view.zoom, view.zoom)
        .post_translate(c, c)
        .post_concat(Transform::from_rotate_at(view.rotation.to_degrees(), c, c))
        .post_translate(view.shift[0] * size, view.shift[1] * size)
}

fn shade_background(pixmap: &mut Pixmap, transform: Transform, view: &ViewParams) {
    let inverse = transform.invert().unwrap_or_default();
    let (w, h) = (pixmap.width(), pixmap.height());
    let data = pixmap.data_mut();
    for y in 0..h {
        for x in 0..w {
            let mut p = tiny_skia::Point::from_xy(x as f32 + 0.5, y as f32 + 0.5);
            inverse.map_point(&mut p);
            let rgb = if (0.0..=1.0).contains(&p.x) && (0.0..=1.0).contains(&p.y) {
                let m = match view.texture {
                    Texture::Plain => 1.0,
                    Texture::Checker { cell, amp } => {
                        let parity = ((p.x / cell).floor() + (p.y / cell).floor()) as i64 & 1;
                        if parity == 0 { 1.0 + amp } else { 1.0 - amp }
                    }
                    Texture::Stripes { period, amp, angle } => {
                        let u = p.x * angle.cos() + p.y * angle.sin();
                        1.0 + amp * (u / period * std::f32::consts::TAU).sin()
                    }
                };
                view.table_rgb
                    .map(|c| (c as f32 * m).clamp(0.0, 255.0) as u8)
            } else {
                FLOOR
            };
            let i = ((y * w + x) * 4) as usize;
            data[i..i + 4].copy_from_slice(&[rgb[0], rgb[1], rgb[2], 255]);
        }
    }
}

fn rect(cx: f32, cy: f32, hx: f32, hy: f32) -> Rect {
    Rect::from_ltrb(cx - hx, cy - hy, cx + hx, cy + hy).expect("positive size")
}

/// Render one frame at `size`×`size`.
pub(crate) fn render(frame: &Frame<'_>, size: u32) -> Image {
    let mut pixmap = Pixmap::new(size, size).expect("non-zero image size");
    let view = frame.view;
    let t = world_transform(size as f32, view);
    shade_background(&mut pixmap, t, view);
    let scene = frame.scene;
    // Stroke widths are in world units (the transform scales them).
    let border = |w: f32| Stroke {
        width: w,
        ..Stroke::default()
    };

    for zone in &scene.zones {
        let rgb = zone.color.map(|c| c.rgb()).unwrap_or([128, 128, 128]);
        let r = rect(zone.center[0], zone.center[1], zone.half, zone.half);
        pixmap.fill_rect(r, &paint(rgb, 90), t, None);
        let path = PathBuilder::from_rect(r);
        pixmap.stroke_path(&path, &paint(rgb, 255), &border(0.012), t, None);
    }
    if let Some(bin) = &scene.bin {
        let r = rect(bin.center[0], bin.center[1], bin.half, bin.half);
        pixmap.fill_rect(r, &paint([120, 85, 55], 255), t, None);
        let inner = rect(
            bin.center[0],
            bin.center[1],
            bin.half - 0.02,
            bin.half - 0.02,
        );
        pixmap.fill_rect(inner, &paint([160, 120, 80], 255), t, None);
    }
    if let Some(belt) = &scene.belt {
        let r = Rect::from_ltrb(0.0, belt.y_min, 1.0, belt.y_max).expect("belt band");
        pixmap.fill_rect(r, &paint([70, 70, 75], 255), t, None);
        // Chevrons point downstream; spacing grows with speed (1.5 s of travel apart).
        let spacing = (belt.speed.abs() * 1.5).max(0.03);
        let dir = belt.speed.signum();
        let mid = 0.5 * (belt.y_min + belt.y_max);
        let half_h = 0.35 * (belt.y_max - belt.y_min);
        let mut x = (frame.belt_travel).rem_euclid(spacing) - spacing;
        while x < 1.0 + spacing {
            let mut pb = PathBuilder::new();
            pb.move_to(x - dir * 0.02, mid + half_h);
            pb.line_to(x + dir * 0.02, mid);
            pb.line_to(x - dir * 0.02, mid - half_h);
            if let Some(path) = pb.finish() {
                pixmap.stroke_path(&path, &paint([150, 150, 155], 255), &border(0.01), t, None);
            }
            x += spacing;
        }
    }
    for (color, p) in &scene.markers {
        if let Some(path) = PathBuilder::from_circle(p[0], p[1], MARKER_RADIUS) {
            pixmap.fill_path(&path, &paint(color.rgb(), 255), FillRule::Winding, t, None);
        }
        if let Some(path) = PathBuilder::from_circle(p[0], p[1], MARKER_RADIUS * 0.4) {
            pixmap.fill_path(
                &path,
                &paint([250, 250, 250], 255),
                FillRule::Winding,
                t,
                None,
            );
        }
    }
    for d in &scene.distractors {
        let path = if d.triangle {
            let mut pb = PathBuilder::new();
            pb.move_to(d.pos[0], d.pos[1] + d.radius);
            pb.line_to(d.pos[0] - d.radius * 0.87, d.pos[1] - d.radius * 0.5);
            pb.line_to(d.pos[0] + d.radius * 0.87, d.pos[1] - d.radius * 0.5);
            pb.close();
            pb.finish()
        } else {
            PathBuilder::from_circle(d.pos[0], d.pos[1], d.radius)
        };
        if let Some(path) = path {
            pixmap.fill_path(&path, &paint(d.rgb, 255), FillRule::Winding, t, None);
        }
    }
    for (spec, (p, v, visible)) in scene.objects.iter().zip(&frame.objects) {
        if !visible {
            continue;
        }
        let speed = (v[0] * v[0] + v[1] * v[1]).sqrt();
        if speed > 0.02 {
            // Half a second of travel, like motion blur.
            let mut pb = PathBuilder::new();
            pb.move_to(p[0] - v[0] * 0.5, p[1] - v[1] * 0.5);
            pb.line_to(p[0], p[1]);
            if let Some(path) = pb.finish() {
                let stroke = Stroke {
                    width: spec.radius() * 1.2,
                    line_cap: tiny_skia::LineCap::Round,
                    ..Stroke::default()
                };
                pixmap.stroke_path(&path, &paint(spec.color.rgb(), 90), &stroke, t, None);
            }
        }
        let rgb = spec.color.rgb();
        match spec.shape {
            ObjectShape::Block => {
                let r = rect(p[0], p[1], spec.radius(), spec.radius());
                pixmap.fill_rect(r, &paint(rgb, 255), t, None);
                let path = PathBuilder::from_rect(r);
                pixmap.stroke_path(
                    &path,
                    &paint(darker(rgb, 0.6), 255),
                    &border(0.008),
                    t,
                    None,
                );
            }
            ObjectShape::Ball => {
                if let Some(path) = PathBuilder::from_circle(p[0], p[1], spec.radius()) {
                    pixmap.fill_path(&path, &paint(rgb, 255), FillRule::Winding, t, None);
                    pixmap.stroke_path(
                        &path,
                        &paint(darker(rgb, 0.6), 255),
                        &border(0.006),
                        t,
                        None,
                    );
                }
            }
        }
    }
    draw_gripper(&mut pixmap, t, frame.gripper_pos, frame.opening);

    let mut rgb: Vec<u8> = pixmap
        .data()
        .chunks_exact(4)
        .flat_map(|px| [px[0], px[1], px[2]])
        .collect();
    apply_light(&mut rgb, view);
    if view.blur {
        box_blur(&mut rgb, size as usize);
    }
    if view.noise_sigma > 0.0 {
        add_noise(&mut rgb, view.noise_sigma, frame.noise_seed);
    }
    Image {
        width: size,
        height: size,
        rgb,
    }
}

/// The pixels of the task's target (its named object, or in `reach` its marker) that the
/// camera sees: the shape as [`render`] fills it (coverage at least one half, without the
/// motion streak), less what the gripper, drawn above it, hides. Row-major, `size`×`size`;
/// all false when the task has no target or the object has left the scene.
pub(crate) fn render_target_mask(frame: &Frame<'_>, size: u32) -> Vec<bool> {
    let mut shape = Pixmap::new(size, size).expect("non-zero image size");
    let t = world_transform(size as f32, frame.view);
    let white = paint([255, 255, 255], 255);
    let scene = frame.scene;
    let target = match (scene.target_object, scene.target_marker) {
        (Some(i), _) => frame
            .objects
            .get(i)
            .filter(|(_, _, visible)| *visible)
            .map(|(p, _, _)| (*p, scene.objects[i].shape, scene.objects[i].radius())),
        (None, Some(i)) => scene
            .markers
            .get(i)
            .map(|(_, p)| (*p, ObjectShape::Ball, MARKER_RADIUS)),
        (None, None) => None,
    };
    let Some((p, kind, radius)) = target else {
        return vec![false; (size * size) as usize];
    };
    match kind {
        ObjectShape::Block => shape.fill_rect(rect(p[0], p[1], radius, radius), &white, t, None),
        ObjectShape::Ball => {
            if let Some(path) = PathBuilder::from_circle(p[0], p[1], radius) {
                shape.fill_path(&path, &white, FillRule::Winding, t, None);
            }
        }
    }
    let mut gripper = Pixmap::new(size, size).expect("non-zero image size");
    draw_gripper(&mut gripper, t, frame.gripper_pos, frame.opening);
    shape
        .data()
        .chunks_exact(4)
        .zip(gripper.data().chunks_exact(4))
        .map(|(s, g)| s[3] >= 128 && g[3] < 128)
        .collect()
}

fn draw_gripper(pixmap: &mut Pixmap, t: Transform, pos: [f32; 2], opening: f32) {
    let dark = paint([55, 55, 65], 255);
    let gap = 0.012 + 0.03 * opening.clamp(0.0, 1.0);
    // Palm bar and two fingers, drawn over what the gripper hovers above.
    pixmap.fill_rect(
        rect(pos[0], pos[1] + 0.03, gap + 0.012, 0.006),
        &dark,
        t,
        None,
    );
    for side in [-1.0, 1.0] {
        let r = rect(pos[0] + side * gap, pos[1], 0.006, 0.032);
        pixmap.fill_rect(r, &dark, t, None);
    }
    if let Some(path) = PathBuilder::from_circle(pos[0], pos[1], GRIPPER_RADIUS * 0.25) {
        pixmap.fill_path(
            &path,
            &paint([230, 230, 235], 255),
            FillRule::Winding,
            t,
            None,
        );
    }
}

fn apply_light(rgb: &mut [u8], view: &ViewParams) {
    if view.brightness == 1.0 && view.gain == [1.0; 3] {
        return;
    }
    let factors = view.gain.map(|g| g * view.brightness);
    for px in rgb.chunks_exact_mut(3) {
        for c in 0..3 {
            px[c] = (px[c] as f32 * factors[c]).round().clamp(0.0, 255.0) as u8;
        }
    }
}

fn box_blur(rgb: &mut [u8], size: usize) {
    let src = rgb.to_vec();
    for y in 0..size {
        for x in 0..size {
            for c in 0..3 {
                let mut sum = 0u32;
                let mut n = 0u32;
                for dy in -1i32..=1 {
                    for dx in -1i32..=1 {
                        let (xx, yy) = (x as i32 + dx, y as i32 + dy);
                        if xx >= 0 && yy >= 0 && (xx as usize) < size && (yy as usize) < size {
                            sum += src[(yy as usize * size + xx as usize) * 3 + c] as u32;
                            n += 1;
                        }
                    }
                }
                rgb[(y * size + x) * 3 + c] = ((sum + n / 2) / n) as u8;
            }
        }
    }
}

fn add_noise(rgb: &mut [u8], sigma: f32, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for v in rgb.iter_mut() {
        // Box-Muller; one normal draw per channel value.
        let u1: f32 = rng.random_range(f32::EPSILON..1.0);
        let u2: f32 = rng.random();
        let z = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
        *v = (*v as f32 + sigma * z).round().clamp(0.0, 255.0) as u8;
    }
}

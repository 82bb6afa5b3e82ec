//! A tiny orthographic rasteriser for the simulated camera.
//!
//! The scene is the hand's collision primitives (capsules, spheres and the
//! palm boxes of [`crate::hand::geometry::LINK_TABLE`], posed by forward
//! kinematics) and the ball, drawn with a depth buffer and shaded by the
//! surface's slope to the view direction (light from the camera). Tactile
//! tips turn red with their contact force. No image crate: everything is
//! rasterised straight into the RGB8 buffer, one bounding box per shape.

use nalgebra::{Point3, Vector3};

use crate::driver::TACTILE_TIPS;
use crate::hand::HandPose;
use crate::hand::geometry::{LINK_TABLE, LinkName, Primitive};

use super::object::DISTAL_LINKS;

/// Where the camera looks from, in the palm frame (orthographic).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraView {
    /// Direction from the scene towards the camera (palm frame; need not be unit).
    pub toward_camera: Vector3<f64>,
    /// Direction that appears up in the image (made orthogonal to the view).
    pub up: Vector3<f64>,
    /// The palm-frame point at the image centre (m).
    pub centre: Point3<f64>,
    /// Width and height of the palm-frame region shown (m); the image keeps
    /// the aspect ratio, fitting this region into the requested size.
    pub extent: [f64; 2],
    /// Background colour (RGB8).
    pub background: [u8; 3],
}

impl Default for CameraView {
    fn default() -> Self {
        Self::top()
    }
}

impl CameraView {
    /// The default "top camera": looking at the palm side from in front of
    /// the palm and above the fingertips (30 degrees up from the palm
    /// normal), fingers pointing up in the image, the thumb on the right.
    /// Shows the fingers, the thumb and the ball in every pose.
    pub fn top() -> Self {
        Self {
            toward_camera: Vector3::new(0.0, -0.866_025, 0.5),
            up: Vector3::z(),
            centre: Point3::new(0.04, -0.04, 0.118),
            extent: [0.19, 0.21],
            background: [34, 44, 60],
        }
    }

    /// Looking straight at the palm (from -y), fingers up, thumb on the right.
    pub fn palm() -> Self {
        Self {
            toward_camera: -Vector3::y(),
            up: Vector3::z(),
            centre: Point3::new(0.04, 0.0, 0.1),
            extent: [0.19, 0.22],
            background: [34, 44, 60],
        }
    }

    /// From the first finger's side (+x): flexion and the ball in profile.
    pub fn side() -> Self {
        Self {
            toward_camera: Vector3::x(),
            up: Vector3::z(),
            centre: Point3::new(0.0, -0.04, 0.1),
            extent: [0.16, 0.22],
            background: [34, 44, 60],
        }
    }

    /// Orthonormal camera basis (right, down, forward), palm frame.
    fn basis(&self) -> [Vector3<f64>; 3] {
        let fwd = (-self.toward_camera).try_normalize(1e-12).unwrap_or_else(Vector3::y);
        let up = (self.up - fwd * self.up.dot(&fwd)).try_normalize(1e-9).unwrap_or_else(|| fwd.cross(&Vector3::x()).normalize());
        let right = fwd.cross(&up);
        [right, -up, fwd]
    }
}

/// What the camera sees (a copy, so rendering runs outside the world lock).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Scene {
    pub(crate) pose: HandPose,
    pub(crate) ball: Option<(Point3<f64>, f64)>,
    pub(crate) tip_force: [f64; TACTILE_TIPS],
}

#[derive(Debug, Clone, Copy)]
enum Shape {
    Sphere { c: [f32; 3], r: f32 },
    Capsule { a: [f32; 3], b: [f32; 3], r: f32 },
    Cuboid { c: [f32; 3], axes: [[f32; 3]; 3], half: [f32; 3] },
}

#[derive(Debug, Clone, Copy)]
struct Item {
    shape: Shape,
    color: [f32; 3],
}

const PALM_COLOR: [f32; 3] = [176.0, 166.0, 152.0];
const LINK_COLOR: [f32; 3] = [128.0, 138.0, 160.0];
const TIP_COLOR: [f32; 3] = [70.0, 72.0, 84.0];
const TOUCH_COLOR: [f32; 3] = [235.0, 50.0, 35.0];
const BALL_COLOR: [f32; 3] = [246.0, 243.0, 232.0];
/// Force (N) at which a tip is drawn fully red.
const TOUCH_FULL_N: f64 = 1.5;

/// A reusable rasteriser (keeps its depth buffer between frames).
#[derive(Debug, Default)]
pub(crate) struct Renderer {
    depth: Vec<f32>,
    items: Vec<Item>,
}

/// Maps palm-frame points to pixel coordinates (x right, y down, depth in pixels).
struct Projection {
    basis: [Vector3<f64>; 3],
    centre: Point3<f64>,
    scale: f64,
    half: [f64; 2],
}

impl Projection {
    fn point(&self, p: &Point3<f64>) -> [f32; 3] {
        let q = p - self.centre;
        [
            (self.half[0] + self.scale * q.dot(&self.basis[0])) as f32,
            (self.half[1] + self.scale * q.dot(&self.basis[1])) as f32,
            (self.scale * q.dot(&self.basis[2])) as f32,
        ]
    }
    fn direction(&self, v: &Vector3<f64>) -> [f32; 3] {
        [v.dot(&self.basis[0]) as f32, v.dot(&self.basis[1]) as f32, v.dot(&self.basis[2]) as f32]
    }
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

impl Renderer {
    /// Renders `scene` into `rgb` (resized to `width * height * 3`).
    pub(crate) fn render(&mut self, view: &CameraView, scene: &Scene, width: u32, height: u32, rgb: &mut Vec<u8>) {
        let (w, h) = (width as usize, height as usize);
        let ext_w = view.extent[0].max(1e-6);
        let ext_h = view.extent[1].max(1e-6);
        let proj = Projection {
            basis: view.basis(),
            centre: view.centre,
            scale: (width as f64 / ext_w).min(height as f64 / ext_h),
            half: [width as f64 * 0.5, height as f64 * 0.5],
        };
        self.build(&proj, scene);

        rgb.clear();
        rgb.resize(w * h * 3, 0);
        for px in rgb.chunks_exact_mut(3) {
            px.copy_from_slice(&view.background);
        }
        self.depth.clear();
        self.depth.resize(w * h, f32::INFINITY);

        let items = std::mem::take(&mut self.items);
        for item in &items {
            match item.shape {
                Shape::Sphere { c, r } => self.capsule(rgb, w, h, c, c, r, item.color),
                Shape::Capsule { a, b, r } => self.capsule(rgb, w, h, a, b, r, item.color),
                Shape::Cuboid { c, axes, half } => self.cuboid(rgb, w, h, c, axes, half, item.color),
            }
        }
        self.items = items;
    }

    fn build(&mut self, proj: &Projection, scene: &Scene) {
        self.items.clear();
        let s = proj.scale as f32;
        for info in &LINK_TABLE {
            let frame = scene.pose.frame(info.frame);
            let tip = DISTAL_LINKS.iter().position(|l| *l == info.link);
            let color = match (info.link, tip) {
                (LinkName::Palm, _) => PALM_COLOR,
                (_, Some(i)) => {
                    let t = (scene.tip_force[i] / TOUCH_FULL_N).clamp(0.0, 1.0) as f32;
                    mix(TIP_COLOR, TOUCH_COLOR, t)
                }
                _ => LINK_COLOR,
            };
            for prim in info.primitives {
                let shape = match *prim {
                    Primitive::Sphere { center, radius } => {
                        Shape::Sphere { c: proj.point(&(frame * Point3::from(center))), r: radius as f32 * s }
                    }
                    Primitive::Capsule { a, b, radius } => Shape::Capsule {
                        a: proj.point(&(frame * Point3::from(a))),
                        b: proj.point(&(frame * Point3::from(b))),
                        r: radius as f32 * s,
                    },
                    Primitive::Box { center, size } => Shape::Cuboid {
                        c: proj.point(&(frame * Point3::from(center))),
                        axes: [Vector3::x(), Vector3::y(), Vector3::z()].map(|v| proj.direction(&(frame.rotation * v))),
                        half: size.map(|v| 0.5 * v as f32 * s),
                    },
                };
                self.items.push(Item { shape, color });
            }
        }
        if let Some((centre, radius)) = scene.ball {
            self.items.push(Item { shape: Shape::Sphere { c: proj.point(&centre), r: radius as f32 * s }, color: BALL_COLOR });
        }
    }

    /// A sphere-swept segment (a sphere when `a == b`).
    #[allow(clippy::too_many_arguments)]
    fn capsule(&mut self, rgb: &mut [u8], w: usize, h: usize, a: [f32; 3], b: [f32; 3], r: f32, color: [f32; 3]) {
        if r <= 0.0 {
            return;
        }
        let Some((x0, x1, y0, y1)) = bbox(a[0].min(b[0]) - r, a[0].max(b[0]) + r, a[1].min(b[1]) - r, a[1].max(b[1]) + r, w, h) else {
            return;
        };
        let (ex, ey, ez) = (b[0] - a[0], b[1] - a[1], b[2] - a[2]);
        let len2 = ex * ex + ey * ey;
        let inv_len2 = if len2 > 1e-12 { 1.0 / len2 } else { 0.0 };
        let r2 = r * r;
        let inv_r = 1.0 / r;
        for y in y0..y1 {
            let py = y as f32 + 0.5 - a[1];
            let row = y * w;
            for x in x0..x1 {
                let px = x as f32 + 0.5 - a[0];
                let t = ((px * ex + py * ey) * inv_len2).clamp(0.0, 1.0);
                let dx = px - t * ex;
                let dy = py - t * ey;
                let d2 = dx * dx + dy * dy;
                if d2 > r2 {
                    continue;
                }
                let hgt = (r2 - d2).sqrt();
                let z = a[2] + t * ez - hgt;
                let idx = row + x;
                if z < self.depth[idx] {
                    self.depth[idx] = z;
                    put(rgb, idx, color, hgt * inv_r);
                }
            }
        }
    }

    /// An oriented box, ray-cast per pixel (slabs) along the view direction.
    #[allow(clippy::too_many_arguments)]
    fn cuboid(&mut self, rgb: &mut [u8], w: usize, h: usize, c: [f32; 3], axes: [[f32; 3]; 3], half: [f32; 3], color: [f32; 3]) {
        // Image-plane half extent of the box around its centre.
        let ext_x: f32 = (0..3).map(|i| (axes[i][0] * half[i]).abs()).sum();
        let ext_y: f32 = (0..3).map(|i| (axes[i][1] * half[i]).abs()).sum();
        let Some((x0, x1, y0, y1)) = bbox(c[0] - ext_x, c[0] + ext_x, c[1] - ext_y, c[1] + ext_y, w, h) else {
            return;
        };
        // Per axis i, the signed distance of the box centre from the ray
        // origin along u_i is `base - ox * u_i.x - oy * u_i.y`; the ray
        // crosses the two faces at `(p -+ half) / u_i.z`.
        struct Slab {
            base: f32,
            ux: f32,
            uy: f32,
            inv_dz: f32,
            half: f32,
            parallel: bool,
        }
        let slabs: [Slab; 3] = std::array::from_fn(|i| {
            let u = axes[i];
            let parallel = u[2].abs() < 1e-6;
            Slab {
                base: c[0] * u[0] + c[1] * u[1] + c[2] * u[2],
                ux: u[0],
                uy: u[1],
                inv_dz: if parallel { 0.0 } else { 1.0 / u[2] },
                half: half[i],
                parallel,
            }
        });
        let shade = axes.map(|u| u[2].abs());
        for y in y0..y1 {
            let oy = y as f32 + 0.5;
            let row = y * w;
            for x in x0..x1 {
                let ox = x as f32 + 0.5;
                let mut t_near = f32::NEG_INFINITY;
                let mut t_far = f32::INFINITY;
                let mut face = 0usize;
                let mut miss = false;
                for (i, s) in slabs.iter().enumerate() {
                    let p = s.base - ox * s.ux - oy * s.uy;
                    if s.parallel {
                        miss |= p.abs() > s.half;
                        continue;
                    }
                    let t1 = (p - s.half) * s.inv_dz;
                    let t2 = (p + s.half) * s.inv_dz;
                    let lo = t1.min(t2);
                    if lo > t_near {
                        t_near = lo;
                        face = i;
                    }
                    t_far = t_far.min(t1.max(t2));
                }
                if miss || t_near > t_far || !t_near.is_finite() {
                    continue;
                }
                let idx = row + x;
                if t_near < self.depth[idx] {
                    self.depth[idx] = t_near;
                    put(rgb, idx, color, shade[face]);
                }
            }
        }
    }
}

/// Pixel range `[x0, x1) x [y0, y1)` covering the given extent, or `None`
/// when it misses the image.
fn bbox(xmin: f32, xmax: f32, ymin: f32, ymax: f32, w: usize, h: usize) -> Option<(usize, usize, usize, usize)> {
    if !(xmax >= 0.0 && ymax >= 0.0 && xmin < w as f32 && ymin < h as f32) {
        return None;
    }
    let x0 = xmin.max(0.0).floor() as usize;
    let y0 = ymin.max(0.0).floor() as usize;
    let x1 = (xmax.ceil().max(0.0) as usize + 1).min(w);
    let y1 = (ymax.ceil().max(0.0) as usize + 1).min(h);
    (x0 < x1 && y0 < y1).then_some((x0, x1, y0, y1))
}

#[inline]
fn put(rgb: &mut [u8], idx: usize, color: [f32; 3], light: f32) {
    let k = 0.35 + 0.65 * light.clamp(0.0, 1.0);
    let o = idx * 3;
    rgb[o] = (color[0] * k) as u8;
    rgb[o + 1] = (color[1] * k) as u8;
    rgb[o + 2] = (color[2] * k) as u8;
}

//! Cameras: a small z-buffered triangle rasteriser over the colliders of a cell.
//!
//! Each drawable collider's shape is turned into a triangle mesh once (parry's `to_trimesh`);
//! a frame transforms the meshes by the colliders' current poses, projects them through a
//! pinhole camera and fills triangles with flat Lambert shading. At 64×64 a frame of the cup
//! cell is ~a few tens of µs, so cameras don't dominate collection.

use rapier3d::prelude::*;

use crate::world::{CupStackingCell, Drawable, Rgb};

/// What a camera can see: the colliders to draw and where the follower wrists are.
pub trait Scene {
    /// Colliders the cameras draw, with their colours.
    fn drawables(&self) -> &[Drawable];
    /// The collider set (current poses).
    fn colliders(&self) -> &ColliderSet;
    /// World pose of follower arm `arm`'s wrist (gripper body), for gripper cameras.
    fn wrist_pose(&self, arm: usize) -> Pose;
}

impl Scene for CupStackingCell {
    fn drawables(&self) -> &[Drawable] {
        CupStackingCell::drawables(self)
    }
    fn colliders(&self) -> &ColliderSet {
        CupStackingCell::colliders(self)
    }
    fn wrist_pose(&self, _arm: usize) -> Pose {
        self.follower_wrist_pose()
    }
}

/// Where a camera is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mount {
    /// Fixed in the world: eye and look-at point [m].
    World {
        /// Camera position.
        eye: [f32; 3],
        /// Point it looks at.
        target: [f32; 3],
    },
    /// On a follower wrist: eye and look-at point in the wrist frame [m].
    Wrist {
        /// Which follower arm (spec order).
        arm: usize,
        /// Camera position in the wrist frame.
        eye: [f32; 3],
        /// Point it looks at, in the wrist frame.
        target: [f32; 3],
    },
}

/// One camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Name (stream `camera/<name>`).
    pub name: String,
    /// Mount.
    pub mount: Mount,
    /// Horizontal field of view [rad].
    pub fov_rad: f32,
}

/// The cup cell's three cameras: overhead, side, gripper.
pub fn cup_cell_cameras() -> Vec<Camera> {
    vec![
        Camera {
            name: "overhead".into(),
            mount: Mount::World {
                eye: [0.2, 0.0, 0.62],
                target: [0.2, 0.0, 0.0],
            },
            fov_rad: 1.0,
        },
        Camera {
            name: "side".into(),
            mount: Mount::World {
                eye: [0.62, -0.05, 0.30],
                target: [0.18, 0.0, 0.05],
            },
            fov_rad: 1.0,
        },
        Camera {
            name: "gripper".into(),
            mount: Mount::Wrist {
                arm: 0,
                // In front of the palm, above the fingers, looking at the grip.
                eye: [0.09, 0.0, 0.03],
                target: [0.17, 0.0, -0.01],
            },
            fov_rad: 1.4,
        },
    ]
}

struct Mesh {
    collider: ColliderHandle,
    vertices: Vec<Vector>,
    triangles: Vec<[u32; 3]>,
    rgb: Rgb,
}

/// Renders RGB frames of a cell.
pub struct Renderer {
    width: usize,
    height: usize,
    meshes: Vec<Mesh>,
    depth: Vec<f32>,
    world_vertices: Vec<Vector>,
    /// The background frame (rgb8).
    background: Vec<u8>,
    /// Skip triangles that face away from the camera (exact for the closed convex meshes here).
    cull_back_faces: bool,
}

impl Renderer {
    /// A renderer for frames of `width × height` pixels.
    pub fn new<S: Scene + ?Sized>(cell: &S, width: usize, height: usize) -> Self {
        let mut meshes = Vec::new();
        for d in cell.drawables() {
            let Some(c) = cell.colliders().get(d.collider) else {
                continue;
            };
            let shape = c.shape();
            let mesh = if let Some(b) = shape.as_cuboid() {
                Some(b.to_trimesh())
            } else if let Some(c) = shape.as_cylinder() {
                Some(c.to_trimesh(12))
            } else {
                shape
                    .as_convex_polyhedron()
                    .map(ConvexPolyhedron::to_trimesh)
            };
            if let Some((vertices, triangles)) = mesh {
                meshes.push(Mesh {
                    collider: d.collider,
                    vertices,
                    triangles,
                    rgb: d.rgb,
                });
            }
        }
        Self {
            width,
            height,
            meshes,
            depth: vec![0.0; width * height],
            world_vertices: Vec::with_capacity(64),
            background: background(width, height),
            cull_back_faces: true,
        }
    }

    /// Frame size (width, height).
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Renders one frame into `rgb` (`3·width·height` bytes, row-major rgb8).
    pub fn render<S: Scene + ?Sized>(&mut self, cell: &S, camera: &Camera, rgb: &mut [u8]) {
        let (w, h) = (self.width, self.height);
        // Background: a dim wall gradient, computed once.
        rgb.copy_from_slice(&self.background);
        self.depth.fill(0.0);
        let (eye, target) = match camera.mount {
            Mount::World { eye, target } => (Vector::from(eye), Vector::from(target)),
            Mount::Wrist { arm, eye, target } => {
                let p = cell.wrist_pose(arm);
                (
                    p.transform_point(Vector::from(eye)),
                    p.transform_point(Vector::from(target)),
                )
            }
        };
        let forward = (target - eye).normalize();
        let up_hint = if forward.z.abs() > 0.95 {
            Vector::X
        } else {
            Vector::Z
        };
        let right = forward.cross(up_hint).normalize();
        let up = right.cross(forward);
        let focal = (w as f32 / 2.0) / (camera.fov_rad / 2.0).tan();
        let light = Vector::new(0.3, -0.4, 1.0).normalize();
        let near = 0.01_f32;
        for m in &self.meshes {
            let Some(c) = cell.colliders().get(m.collider) else {
                continue;
            };
            let pose = c.position();
            self.world_vertices.clear();
            self.world_vertices
                .extend(m.vertices.iter().map(|v| pose.transform_point(*v)));
            for t in &m.triangles {
                let p = [0, 1, 2].map(|k| self.world_vertices[t[k] as usize]);
                let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
                let intensity = 0.35 + 0.65 * n.dot(light).abs();
                let col = m.rgb.map(|c| (f32::from(c) * intensity).min(255.0) as u8);
                // Camera-space vertices (x right, y up, z forward), clipped to z ≥ near.
                let cam = p.map(|v| {
                    let d = v - eye;
                    [d.dot(right), d.dot(up), d.dot(forward)]
                });
                let mut poly = [[0.0_f32; 3]; 4];
                let mut n_poly = 0;
                for k in 0..3 {
                    let (a, b) = (cam[k], cam[(k + 1) % 3]);
                    if a[2] >= near {
                        poly[n_poly] = a;
                        n_poly += 1;
                    }
                    if (a[2] >= near) != (b[2] >= near) {
                        let t = (near - a[2]) / (b[2] - a[2]);
                        poly[n_poly] = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), near];
                        n_poly += 1;
                    }
                }
                let project = |v: [f32; 3]| {
                    // 1/z is linear in screen space: perspective-correct depth.
                    (
                        w as f32 / 2.0 + v[0] / v[2] * focal,
                        h as f32 / 2.0 - v[1] / v[2] * focal,
                        1.0 / v[2],
                    )
                };
                for fan in 1..n_poly.saturating_sub(1) {
                    let screen = [project(poly[0]), project(poly[fan]), project(poly[fan + 1])];
                    fill_triangle(
                        &screen,
                        col,
                        w,
                        h,
                        self.cull_back_faces,
                        &mut self.depth,
                        rgb,
                    );
                }
            }
        }
    }
}

fn background(w: usize, h: usize) -> Vec<u8> {
    let mut rgb = vec![0u8; 3 * w * h];
    for y in 0..h {
        let shade = 90 + (60 * y / h.max(1)) as u8;
        for x in 0..w {
            let i = 3 * (y * w + x);
            rgb[i..i + 3].copy_from_slice(&[shade, shade, shade.saturating_add(25)]);
        }
    }
    rgb
}

/// Fills a screen-space triangle (third coordinate 1/depth) with a depth test (nearer = larger). Edge functions are stepped incrementally
/// along each row (no division per pixel). Screen y points down, so a triangle whose vertices
/// run counter-clockwise seen from outside the mesh has negative signed area here.
fn fill_triangle(
    s: &[(f32, f32, f32); 3],
    col: Rgb,
    w: usize,
    h: usize,
    cull: bool,
    depth: &mut [f32],
    rgb: &mut [u8],
) {
    let area = (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[1].1 - s[0].1) * (s[2].0 - s[0].0);
    if area.abs() < 1e-9 || (cull && area > 0.0) {
        return;
    }
    let min_x = s
        .iter()
        .map(|p| p.0)
        .fold(f32::INFINITY, f32::min)
        .floor()
        .max(0.0);
    let max_x = s
        .iter()
        .map(|p| p.0)
        .fold(f32::NEG_INFINITY, f32::max)
        .ceil()
        .min(w as f32 - 1.0);
    let min_y = s
        .iter()
        .map(|p| p.1)
        .fold(f32::INFINITY, f32::min)
        .floor()
        .max(0.0);
    let max_y = s
        .iter()
        .map(|p| p.1)
        .fold(f32::NEG_INFINITY, f32::max)
        .ceil()
        .min(h as f32 - 1.0);
    if max_x < min_x || max_y < min_y {
        return;
    }
    let inv = 1.0 / area;
    // Barycentric weight of vertex k at (px, py): e_k(px, py) / area, linear in px and py.
    let edge = |a: usize, b: usize, px: f32, py: f32| {
        (s[a].0 - px) * (s[b].1 - py) - (s[a].1 - py) * (s[b].0 - px)
    };
    let (x0, x1, y0, y1) = (
        min_x as usize,
        max_x as usize,
        min_y as usize,
        max_y as usize,
    );
    // d/dpx of e(a, b) = −(s[b].1 − py) + (s[a].1 − py) = s[a].1 − s[b].1
    let dx0 = (s[1].1 - s[2].1) * inv;
    let dx1 = (s[2].1 - s[0].1) * inv;
    let dz = dx0 * s[0].2 + dx1 * s[1].2 + (-dx0 - dx1) * s[2].2;
    for y in y0..=y1 {
        let py = y as f32 + 0.5;
        let px = x0 as f32 + 0.5;
        let mut w0 = edge(1, 2, px, py) * inv;
        let mut w1 = edge(2, 0, px, py) * inv;
        // Only the span of this row where every weight is ≥ 0 (each is linear in x).
        let w2 = 1.0 - w0 - w1;
        let (mut lo, mut hi) = (0.0_f32, (x1 - x0) as f32);
        for (wk, dk) in [(w0, dx0), (w1, dx1), (w2, -dx0 - dx1)] {
            if dk > 0.0 {
                lo = lo.max(-wk / dk);
            } else if dk < 0.0 {
                hi = hi.min(wk / -dk);
            } else if wk < 0.0 {
                hi = -1.0;
            }
        }
        if hi < lo {
            continue;
        }
        // One pixel of slack each side; the per-pixel test below stays exact.
        let start = (lo.floor() - 1.0).max(0.0) as usize;
        let end = ((hi.ceil() + 1.0) as usize).min(x1 - x0);
        let skip = start as f32;
        w0 += dx0 * skip;
        w1 += dx1 * skip;
        let mut z = w0 * s[0].2 + w1 * s[1].2 + (1.0 - w0 - w1) * s[2].2;
        let row = y * w;
        for x in x0 + start..=x0 + end {
            if w0 >= 0.0 && w1 >= 0.0 && w0 + w1 <= 1.0 {
                let i = row + x;
                if z > depth[i] {
                    depth[i] = z;
                    rgb[3 * i..3 * i + 3].copy_from_slice(&col);
                }
            }
            w0 += dx0;
            w1 += dx1;
            z += dz;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The overhead camera sees the white cup and the red base cups; moving the cup moves its
    /// pixels (a policy has to look to find it).
    #[test]
    fn overhead_camera_shows_cups_and_depends_on_layout() {
        let cams = cup_cell_cameras();
        let count = |seed: u64| {
            let cell = CupStackingCell::new(seed);
            let mut r = Renderer::new(&cell, 64, 64);
            let mut img = vec![0u8; 64 * 64 * 3];
            r.render(&cell, &cams[0], &mut img);
            let white: Vec<usize> = (0..64 * 64)
                .filter(|i| img[3 * i] > 200 && img[3 * i + 1] > 200 && img[3 * i + 2] > 200)
                .collect();
            let red = (0..64 * 64)
                .filter(|i| img[3 * i] > 150 && img[3 * i + 1] < 90)
                .count();
            (white, red)
        };
        let (w1, red) = count(1);
        assert!(w1.len() > 10, "cup visible: {} px", w1.len());
        assert!(red > 10, "base cups visible: {red} px");
        let (w2, _) = count(99);
        assert_ne!(w1, w2, "cup pixels move with the layout");
    }

    /// Back-face culling only skips hidden faces: every camera's frame is the same with it.
    #[test]
    fn back_face_culling_does_not_change_the_image() {
        let cell = CupStackingCell::new(4);
        for cam in &cup_cell_cameras() {
            let mut frames = Vec::new();
            for cull in [false, true] {
                let mut r = Renderer::new(&cell, 48, 40);
                r.cull_back_faces = cull;
                let mut img = vec![0u8; 48 * 40 * 3];
                r.render(&cell, cam, &mut img);
                frames.push(img);
            }
            let differing = frames[0]
                .iter()
                .zip(&frames[1])
                .filter(|(a, b)| a != b)
                .count();
            assert!(differing <= 6, "{}: {differing} bytes differ", cam.name);
        }
    }
}

//! Cameras: a small z-buffered triangle rasteriser over the colliders of a cell.
//!
//! Each drawable collider's shape is turned into a triangle mesh once (parry's `to_trimesh`);
//! a frame transforms the meshes by the colliders' current poses, projects them through a
//! pinhole camera and fills triangles with flat Lambert shading. At 64×64 a frame of the cup
//! cell is ~a few tens of µs, so cameras don't dominate collection.

use rapier3d::prelude::*;

use crate::world::{CupStackingCell, Rgb};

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
    /// On the follower's wrist: eye and look-at point in the wrist frame [m].
    Wrist {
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
                eye: [0.02, 0.0, 0.05],
                target: [0.16, 0.0, -0.01],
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
}

impl Renderer {
    /// A renderer for frames of `width × height` pixels.
    pub fn new(cell: &CupStackingCell, width: usize, height: usize) -> Self {
        let mut meshes = Vec::new();
        for d in cell.drawables() {
            let Some(c) = cell.colliders().get(d.collider) else {
                continue;
            };
            let shape = c.shape();
            let mesh = if let Some(b) = shape.as_cuboid() {
                Some(b.to_trimesh())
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
            depth: vec![f32::INFINITY; width * height],
            world_vertices: Vec::with_capacity(64),
        }
    }

    /// Frame size (width, height).
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Renders one frame into `rgb` (`3·width·height` bytes, row-major rgb8).
    pub fn render(&mut self, cell: &CupStackingCell, camera: &Camera, rgb: &mut [u8]) {
        let (w, h) = (self.width, self.height);
        // Background: a dim wall gradient.
        for y in 0..h {
            let shade = 90 + (60 * y / h.max(1)) as u8;
            for x in 0..w {
                let i = 3 * (y * w + x);
                rgb[i] = shade;
                rgb[i + 1] = shade;
                rgb[i + 2] = shade.saturating_add(25);
            }
        }
        self.depth.fill(f32::INFINITY);
        let (eye, target) = match camera.mount {
            Mount::World { eye, target } => (Vector::from(eye), Vector::from(target)),
            Mount::Wrist { eye, target } => {
                let p = cell.follower_wrist_pose();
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
                let mut screen = [(0.0_f32, 0.0_f32, 0.0_f32); 3];
                let mut behind = false;
                for k in 0..3 {
                    let d = p[k] - eye;
                    let z = d.dot(forward);
                    if z < near {
                        behind = true;
                        break;
                    }
                    screen[k] = (
                        w as f32 / 2.0 + d.dot(right) / z * focal,
                        h as f32 / 2.0 - d.dot(up) / z * focal,
                        z,
                    );
                }
                if !behind {
                    fill_triangle(&screen, col, w, h, &mut self.depth, rgb);
                }
            }
        }
    }
}

fn fill_triangle(
    s: &[(f32, f32, f32); 3],
    col: Rgb,
    w: usize,
    h: usize,
    depth: &mut [f32],
    rgb: &mut [u8],
) {
    let area = (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[1].1 - s[0].1) * (s[2].0 - s[0].0);
    if area.abs() < 1e-9 {
        return;
    }
    let min_x = s
        .iter()
        .map(|p| p.0)
        .fold(f32::INFINITY, f32::min)
        .floor()
        .max(0.0) as usize;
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
        .max(0.0) as usize;
    let max_y = s
        .iter()
        .map(|p| p.1)
        .fold(f32::NEG_INFINITY, f32::max)
        .ceil()
        .min(h as f32 - 1.0);
    if max_x < 0.0 || max_y < 0.0 {
        return;
    }
    let (max_x, max_y) = (max_x as usize, max_y as usize);
    for y in min_y..=max_y {
        let py = y as f32 + 0.5;
        for x in min_x..=max_x {
            let px = x as f32 + 0.5;
            let w0 = ((s[1].0 - px) * (s[2].1 - py) - (s[1].1 - py) * (s[2].0 - px)) / area;
            let w1 = ((s[2].0 - px) * (s[0].1 - py) - (s[2].1 - py) * (s[0].0 - px)) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let z = w0 * s[0].2 + w1 * s[1].2 + w2 * s[2].2;
            let i = y * w + x;
            if z < depth[i] {
                depth[i] = z;
                rgb[3 * i..3 * i + 3].copy_from_slice(&col);
            }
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
}

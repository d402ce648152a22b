//! Camera model: pinhole intrinsics of GraspNet's two cameras, look-at poses in the OpenCV
//! convention (x right, y down, z forward), and the arc of views around the table centre.

use super::rng::Rng;
use parry3d::math::{Mat3, Pose, Rotation, Vector};

/// Pinhole intrinsics of an image of `width × height` pixels. Pixel (u, v) has its centre at
/// integer coordinates: a camera-frame point projects to `u = fx·x/z + cx`, `v = fy·y/z + cy`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
}

impl Intrinsics {
    /// GraspNet-1Billion's Kinect (Azure Kinect), 1280×720 (spec/graspnet.md §4.3).
    pub const KINECT: Intrinsics = Intrinsics {
        fx: 631.548_64,
        fy: 631.207_5,
        cx: 638.435_2,
        cy: 366.499_05,
        width: 1280,
        height: 720,
    };

    /// GraspNet-1Billion's RealSense D435, 1280×720 (spec/graspnet.md §4.3).
    pub const REALSENSE: Intrinsics = Intrinsics {
        fx: 927.169_74,
        fy: 927.366_9,
        cx: 651.315_06,
        cy: 349.621_34,
        width: 1280,
        height: 720,
    };

    /// The same camera at another resolution: focal lengths scale with the image, and the
    /// principal point keeps its place relative to pixel edges (`c' = (c + ½)·s − ½`).
    pub fn resized(&self, width: u32, height: u32) -> Intrinsics {
        let sx = width as f32 / self.width as f32;
        let sy = height as f32 / self.height as f32;
        Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        }
    }

    /// Reduces resolution by an integer factor (2 → 640×360 from 1280×720).
    pub fn downscaled(&self, factor: u32) -> Intrinsics {
        self.resized(self.width / factor.max(1), self.height / factor.max(1))
    }

    /// Row-major 3×3 K, as in GraspNet's `camK.npy`.
    pub fn matrix(&self) -> [[f32; 3]; 3] {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }

    /// Camera-frame direction (z = 1) through pixel (u, v).
    #[inline]
    pub fn ray_dir(&self, u: f32, v: f32) -> Vector {
        Vector::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Pixel coordinates of a camera-frame point (z > 0).
    #[inline]
    pub fn project(&self, p: Vector) -> (f32, f32) {
        (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)
    }

    /// Back-projects pixel (u, v) at depth z (metres) into the camera frame.
    #[inline]
    pub fn back_project(&self, u: f32, v: f32, z: f32) -> [f32; 3] {
        [(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z]
    }
}

/// Camera → world pose of a camera at `eye` looking at `target`, OpenCV axes (x right, y down,
/// z forward), with world +z (the table normal) as up.
pub fn look_at(eye: Vector, target: Vector) -> Pose {
    let z = (target - eye).normalize();
    let mut x = z.cross(Vector::Z);
    if x.length_squared() < 1e-10 {
        x = Vector::X; // looking straight down: any right vector will do
    }
    let x = x.normalize();
    let y = z.cross(x);
    let rot = Rotation::from_mat3(&Mat3::from_cols(x, y, z));
    Pose::from_parts(eye, rot)
}

/// Where the views of a scene are: an arc around the table centre, like GraspNet's robot-held
/// camera. View k of n sweeps the azimuth over `azimuth_span_deg` (starting at a random angle)
/// while the elevation and distance oscillate twice between their bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trajectory {
    pub num_views: usize,
    /// Distance from the target, metres (GraspNet: about 0.5–0.8).
    pub distance: (f32, f32),
    /// Elevation above the table plane, degrees.
    pub elevation_deg: (f32, f32),
    pub azimuth_span_deg: f32,
    /// Look-at point in the table frame.
    pub target: [f32; 3],
}

impl Default for Trajectory {
    fn default() -> Self {
        Trajectory {
            num_views: 256,
            distance: (0.5, 0.8),
            elevation_deg: (40.0, 75.0),
            azimuth_span_deg: 180.0,
            target: [0.0, 0.0, 0.0],
        }
    }
}

impl Trajectory {
    /// Camera → table poses of every view.
    pub fn camera_poses(&self, rng: &mut Rng) -> Vec<Pose> {
        let az0 = rng.range(0.0, std::f32::consts::TAU);
        let target = Vector::from_array(self.target);
        let n = self.num_views.max(1);
        (0..n)
            .map(|k| {
                let s = if n == 1 {
                    0.5
                } else {
                    k as f32 / (n - 1) as f32
                };
                let az = az0 + self.azimuth_span_deg.to_radians() * (s - 0.5);
                let wave = 0.5 - 0.5 * (std::f32::consts::TAU * 2.0 * s).cos();
                let el = (self.elevation_deg.0
                    + (self.elevation_deg.1 - self.elevation_deg.0) * wave)
                    .to_radians();
                let d = self.distance.1 - (self.distance.1 - self.distance.0) * wave;
                let eye =
                    target + d * Vector::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                look_at(eye, target)
            })
            .collect()
    }
}

/// Row-major 4×4 matrix of a pose (GraspNet's `.npy` pose layout).
pub fn pose_to_rows(p: &Pose) -> [[f32; 4]; 4] {
    let m = Mat3::from_quat(p.rotation);
    let t = p.translation;
    let c = [m.x_axis, m.y_axis, m.z_axis];
    let mut r = [[0f32; 4]; 4];
    for (i, row) in r.iter_mut().take(3).enumerate() {
        for j in 0..3 {
            row[j] = c[j][i];
        }
        row[3] = t[i];
    }
    r[3] = [0.0, 0.0, 0.0, 1.0];
    r
}

/// The pose of a row-major 4×4 rigid matrix (the rotation is re-orthonormalised through a
/// quaternion).
pub fn pose_from_rows(r: &[[f32; 4]; 4]) -> Pose {
    let m = Mat3::from_cols(
        Vector::new(r[0][0], r[1][0], r[2][0]),
        Vector::new(r[0][1], r[1][1], r[2][1]),
        Vector::new(r[0][2], r[1][2], r[2][2]),
    );
    Pose::from_parts(
        Vector::new(r[0][3], r[1][3], r[2][3]),
        Rotation::from_mat3(&m).normalize(),
    )
}

/// Row-major 3×3 rotation of a pose (the runtime's `[f32; 9]` convention).
pub fn rotation_rows(p: &Pose) -> [f32; 9] {
    let r = pose_to_rows(p);
    [
        r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_is_opencv() {
        // Camera above the origin at +x, looking at the origin.
        let p = look_at(Vector::new(1.0, 0.0, 1.0), Vector::ZERO);
        let fwd = p.rotation * Vector::Z;
        assert!((fwd - Vector::new(-1.0, 0.0, -1.0).normalize()).length() < 1e-5);
        let down = p.rotation * Vector::Y; // image down points away from the table normal
        assert!(down.z < 0.0);
        // Target projects to the principal point.
        let k = Intrinsics::KINECT;
        let (u, v) = k.project(p.inverse_transform_point(Vector::ZERO));
        assert!((u - k.cx).abs() < 1e-3 && (v - k.cy).abs() < 1e-3);
    }

    #[test]
    fn rows_round_trip_and_resize() {
        let p = look_at(Vector::new(0.3, -0.2, 0.6), Vector::new(0.01, 0.02, 0.0));
        let q = pose_from_rows(&pose_to_rows(&p));
        assert!((p.translation - q.translation).length() < 1e-6);
        assert!(p.rotation.dot(q.rotation).abs() > 1.0 - 1e-6);
        let k = Intrinsics::KINECT.downscaled(2);
        assert_eq!((k.width, k.height), (640, 360));
        assert!((k.fx - 315.774).abs() < 1e-2);
    }
}

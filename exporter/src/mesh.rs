//! Triangle meshes and the objects made from them: loading (OBJ, PLY ascii/binary), procedural
//! families sized from a seed, mass properties, stable resting poses on a table, and the parry3d
//! shapes (triangle mesh, convex hull) used for ray casting and collision queries.
//!
//! Units are metres throughout. Object frames are whatever the mesh file uses; procedural meshes
//! are centred on their bounding box.

use crate::scene::rng::Rng;
use anyhow::{bail, ensure, Context, Result};
use parry3d::math::{Pose, Rotation, Vector};
use parry3d::shape::{ConvexPolyhedron, TriMesh, TriMeshFlags};
use std::collections::HashMap;
use std::f32::consts::{PI, TAU};
use std::path::{Path, PathBuf};

/// An indexed triangle mesh in metres.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

#[inline]
fn v3(p: [f32; 3]) -> Vector {
    Vector::new(p[0], p[1], p[2])
}

impl Mesh {
    /// Loads `.obj` or `.ply` by extension.
    pub fn load(path: &Path) -> Result<Mesh> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("obj") => Self::load_obj(path),
            Some("ply") => Self::load_ply(path),
            _ => bail!(
                "{}: unknown mesh extension (want .obj or .ply)",
                path.display()
            ),
        }
    }

    /// Loads a Wavefront OBJ: `v` and `f` lines (polygons fan-triangulated, `v/vt/vn` and negative
    /// indices accepted); everything else is ignored.
    pub fn load_obj(path: &Path) -> Result<Mesh> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse_obj(&text).with_context(|| format!("parsing {}", path.display()))
    }

    pub fn parse_obj(text: &str) -> Result<Mesh> {
        let mut m = Mesh::default();
        for (ln, line) in text.lines().enumerate() {
            let mut it = line.split_whitespace();
            match it.next() {
                Some("v") => {
                    let mut p = [0f32; 3];
                    for c in &mut p {
                        *c = it
                            .next()
                            .context("short vertex")?
                            .parse()
                            .with_context(|| format!("line {}", ln + 1))?;
                    }
                    m.vertices.push(p);
                }
                Some("f") => {
                    let nv = m.vertices.len() as i64;
                    let idx: Vec<u32> = it
                        .map(|tok| {
                            let i: i64 = tok.split('/').next().unwrap_or("").parse()?;
                            let i = if i < 0 { nv + i } else { i - 1 };
                            if i < 0 || i >= nv {
                                bail!("face index {tok} out of range on line {}", ln + 1);
                            }
                            Ok(i as u32)
                        })
                        .collect::<Result<_>>()?;
                    for k in 1..idx.len().saturating_sub(1) {
                        m.triangles.push([idx[0], idx[k], idx[k + 1]]);
                    }
                }
                _ => {}
            }
        }
        if m.triangles.is_empty() {
            bail!("mesh has no faces");
        }
        Ok(m)
    }

    /// Loads a PLY file (ascii, binary little or big endian).
    pub fn load_ply(path: &Path) -> Result<Mesh> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse_ply(&bytes).with_context(|| format!("parsing {}", path.display()))
    }

    /// Parses PLY: the `vertex` element's `x y z` and the `face` element's index list
    /// (`vertex_indices` or `vertex_index`, polygons fan-triangulated); other elements and
    /// properties are skipped.
    pub fn parse_ply(bytes: &[u8]) -> Result<Mesh> {
        let (vertices, faces) =
            econgrasp_runtime::input::parse_ply_mesh(bytes).map_err(anyhow::Error::msg)?;
        let mut triangles = Vec::new();
        for f in &faces {
            for k in 1..f.len().saturating_sub(1) {
                triangles.push([f[0], f[k], f[k + 1]]);
            }
        }
        ensure!(!triangles.is_empty(), "mesh has no faces");
        let nv = vertices.len() as u32;
        ensure!(
            triangles.iter().flatten().all(|&i| i < nv),
            "face index out of range"
        );
        Ok(Mesh {
            vertices,
            triangles,
        })
    }

    /// Writes the mesh as an OBJ (for looking at procedural objects in a viewer).
    pub fn to_obj_string(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        for v in &self.vertices {
            let _ = writeln!(s, "v {} {} {}", v[0], v[1], v[2]);
        }
        for t in &self.triangles {
            let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
        }
        s
    }

    /// Axis-aligned bounds (min, max).
    pub fn aabb(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for v in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        (lo, hi)
    }

    /// The mesh with every vertex mapped by `pose`.
    pub fn transformed(&self, pose: &Pose) -> Mesh {
        Mesh {
            vertices: self
                .vertices
                .iter()
                .map(|&p| (pose * v3(p)).to_array())
                .collect(),
            triangles: self.triangles.clone(),
        }
    }

    /// Appends another mesh (a separate connected component).
    pub fn append(&mut self, other: &Mesh) {
        let off = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + off, t[1] + off, t[2] + off]),
        );
    }

    /// Signed volume (positive for a closed outward-oriented mesh) and its centroid.
    pub fn volume_and_centroid(&self) -> (f32, [f32; 3]) {
        let mut vol = 0f64;
        let mut c = [0f64; 3];
        for t in &self.triangles {
            let a = self.vertices[t[0] as usize].map(|x| x as f64);
            let b = self.vertices[t[1] as usize].map(|x| x as f64);
            let d = self.vertices[t[2] as usize].map(|x| x as f64);
            let v = (a[0] * (b[1] * d[2] - b[2] * d[1]) - a[1] * (b[0] * d[2] - b[2] * d[0])
                + a[2] * (b[0] * d[1] - b[1] * d[0]))
                / 6.0;
            vol += v;
            for k in 0..3 {
                c[k] += v * (a[k] + b[k] + d[k]) / 4.0;
            }
        }
        if vol.abs() < 1e-15 {
            return (0.0, [0.0; 3]);
        }
        (vol as f32, c.map(|x| (x / vol) as f32))
    }

    /// Total area and the area-weighted centroid of the surface.
    pub fn area_and_surface_centroid(&self) -> (f32, [f32; 3]) {
        let mut area = 0f64;
        let mut c = [0f64; 3];
        for t in &self.triangles {
            let a = v3(self.vertices[t[0] as usize]);
            let b = v3(self.vertices[t[1] as usize]);
            let d = v3(self.vertices[t[2] as usize]);
            let ar = 0.5 * (b - a).cross(d - a).length() as f64;
            let m = (a + b + d) / 3.0;
            area += ar;
            for k in 0..3 {
                c[k] += ar * m[k] as f64;
            }
        }
        if area <= 0.0 {
            return (0.0, [0.0; 3]);
        }
        (area as f32, c.map(|x| (x / area) as f32))
    }

    /// Fraction of edges that are not shared by exactly two triangles (0 for a closed manifold).
    pub fn open_edge_fraction(&self) -> f32 {
        let mut count: HashMap<(u32, u32), u32> = HashMap::with_capacity(self.triangles.len() * 3);
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *count.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        if count.is_empty() {
            return 1.0;
        }
        count.values().filter(|&&c| c != 2).count() as f32 / count.len() as f32
    }

    /// Centre of mass assuming uniform density: the volume centroid when the mesh is (nearly)
    /// closed and that centroid is inside the bounding box, else the area-weighted surface
    /// centroid (scans with holes).
    pub fn center_of_mass(&self) -> [f32; 3] {
        let (vol, c) = self.volume_and_centroid();
        let (lo, hi) = self.aabb();
        let inside = (0..3).all(|k| c[k] >= lo[k] && c[k] <= hi[k]);
        if vol.abs() > 1e-12 && inside && self.open_edge_fraction() < 0.02 {
            c
        } else {
            self.area_and_surface_centroid().1
        }
    }

    /// The parry3d triangle mesh (duplicate vertices merged; pseudo-normals when the topology
    /// allows, which inside/outside point queries need).
    pub fn to_trimesh(&self) -> Result<TriMesh> {
        ensure!(!self.triangles.is_empty(), "mesh has no faces");
        let verts: Vec<Vector> = self.vertices.iter().map(|&p| v3(p)).collect();
        let tris: Vec<[u32; 3]> = self
            .triangles
            .iter()
            .copied()
            .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
            .collect();
        let oriented = TriMeshFlags::ORIENTED | TriMeshFlags::MERGE_DUPLICATE_VERTICES;
        match TriMesh::with_flags(verts.clone(), tris.clone(), oriented) {
            Ok(m) => Ok(m),
            Err(_) => TriMesh::new(verts, tris).map_err(|e| anyhow::anyhow!("trimesh: {e:?}")),
        }
    }

    /// Convex hull of the vertices (outward-oriented triangles).
    pub fn convex_hull(&self) -> Result<Mesh> {
        let pts: Vec<Vector> = self.vertices.iter().map(|&p| v3(p)).collect();
        let (v, t) = parry3d::transformation::try_convex_hull(&pts)
            .map_err(|e| anyhow::anyhow!("convex hull: {e:?}"))?;
        ensure!(!t.is_empty(), "convex hull is degenerate");
        Ok(Mesh {
            vertices: v.iter().map(|p| p.to_array()).collect(),
            triangles: t,
        })
    }

    /// Stable resting poses on a horizontal table (see [`StablePose`]), most probable first.
    ///
    /// Faces of the convex hull are grouped by normal (within 1°, so scanned flat faces count as
    /// one); a face is stable when the projection of the centre of mass along its normal falls
    /// inside it. Probability of a face: the solid angle it subtends from the centre of mass
    /// (the quasi-static estimate), normalised over the stable faces. Deterministic.
    pub fn stable_poses(&self) -> Result<Vec<StablePose>> {
        stable::stable_poses(self, self.center_of_mass())
    }
}

/// One way an object rests on a table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StablePose {
    /// Object frame → rest frame: the resting face lies on z = 0, the object above it, and the
    /// centre of mass on the z axis (x = y = 0). A scene adds a yaw about z and a translation.
    pub pose: Pose,
    /// Probability of landing on this face (sums to 1 over the returned poses).
    pub probability: f32,
    /// Outward normal of the resting face in the object frame (points down after `pose`).
    pub normal: [f32; 3],
}

mod stable {
    use super::*;

    pub(super) fn stable_poses(mesh: &Mesh, com: [f32; 3]) -> Result<Vec<StablePose>> {
        let hull = mesh.convex_hull()?;
        let com = v3(com);
        let (lo, hi) = hull.aabb();
        let size = (0..3).map(|k| hi[k] - lo[k]).fold(0f32, f32::max).max(1e-6);
        // Hull triangles with their normals and areas, largest first (stable grouping order).
        let mut tris: Vec<(usize, Vector, f32)> = hull
            .triangles
            .iter()
            .enumerate()
            .filter_map(|(i, t)| {
                let a = v3(hull.vertices[t[0] as usize]);
                let b = v3(hull.vertices[t[1] as usize]);
                let c = v3(hull.vertices[t[2] as usize]);
                let n = (b - a).cross(c - a);
                let l = n.length();
                (l > 1e-12).then(|| (i, n / l, 0.5 * l))
            })
            .collect();
        tris.sort_by(|a, b| b.2.total_cmp(&a.2).then(a.0.cmp(&b.0)));
        let cos_tol = (1.0f32).to_radians().cos();
        let mut groups: Vec<(Vector, Vec<usize>)> = Vec::new();
        for &(i, n, area) in &tris {
            match groups.iter_mut().find(|g| g.0.normalize().dot(n) > cos_tol) {
                Some(g) => {
                    g.0 += n * area;
                    g.1.push(i);
                }
                None => groups.push((n * area, vec![i])),
            }
        }
        let mut out = Vec::new();
        for (nsum, members) in &groups {
            let n = nsum.normalize();
            // Supporting plane in direction n; project the centre of mass onto it.
            let h = hull
                .vertices
                .iter()
                .map(|&p| v3(p).dot(n))
                .fold(f32::NEG_INFINITY, f32::max);
            let p = com + n * (h - com.dot(n));
            let mut inside = false;
            let mut solid = 0f32;
            for &ti in members {
                let t = hull.triangles[ti];
                let [a, b, c] = t.map(|k| v3(hull.vertices[k as usize]));
                // Lift the triangle onto the supporting plane before the in-triangle test.
                let [a, b, c] = [a, b, c].map(|q| q + n * (h - q.dot(n)));
                if point_in_triangle(p, a, b, c, n, 1e-6 * size) {
                    inside = true;
                }
                solid += solid_angle(a - com, b - com, c - com).abs();
            }
            if inside {
                out.push((n, solid));
            }
        }
        ensure!(!out.is_empty(), "no stable face found");
        let total: f32 = out.iter().map(|x| x.1).sum();
        let mut poses: Vec<StablePose> = out
            .into_iter()
            .map(|(n, s)| {
                let rot = Rotation::from_rotation_arc(n, Vector::NEG_Z);
                let r = Pose::from_rotation(rot);
                let min_z = mesh
                    .vertices
                    .iter()
                    .map(|&q| (r * v3(q)).z)
                    .fold(f32::INFINITY, f32::min);
                let c = r * com;
                let pose = Pose::from_parts(Vector::new(-c.x, -c.y, -min_z), rot);
                StablePose {
                    pose,
                    probability: if total > 0.0 { s / total } else { 0.0 },
                    normal: n.to_array(),
                }
            })
            .collect();
        poses.sort_by(|a, b| b.probability.total_cmp(&a.probability));
        Ok(poses)
    }

    /// Whether p (on the triangle's plane) lies inside triangle abc with outward normal n,
    /// strictly by more than `eps` from every edge.
    fn point_in_triangle(p: Vector, a: Vector, b: Vector, c: Vector, n: Vector, eps: f32) -> bool {
        let e = |u: Vector, v: Vector| {
            let d = v - u;
            let l = d.length().max(1e-12);
            (d.cross(p - u)).dot(n) / l
        };
        // Same orientation as the hull triangle: all signed edge distances positive.
        e(a, b) > -eps && e(b, c) > -eps && e(c, a) > -eps
    }

    /// Solid angle of triangle (a, b, c) seen from the origin (Van Oosterom–Strackee).
    fn solid_angle(a: Vector, b: Vector, c: Vector) -> f32 {
        let (la, lb, lc) = (a.length(), b.length(), c.length());
        let num = a.dot(b.cross(c));
        let den = la * lb * lc + a.dot(b) * lc + a.dot(c) * lb + b.dot(c) * la;
        2.0 * num.atan2(den)
    }
}

/// Procedural object families (closed, outward-oriented meshes, centred on their bounding box).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Family {
    Box,
    Cylinder,
    Ellipsoid,
    Cone,
    Capsule,
    Torus,
    Mug,
    Bottle,
    Bowl,
    /// Convex hull of a few random points: flat facets and sharp edges, like the Dex-Net
    /// adversarial objects' faceted parts.
    Polytope,
    /// A random star-shaped polygon extruded: concave notches and parallel faces.
    Prism,
}

impl Family {
    pub const ALL: [Family; 11] = [
        Family::Box,
        Family::Cylinder,
        Family::Ellipsoid,
        Family::Cone,
        Family::Capsule,
        Family::Torus,
        Family::Mug,
        Family::Bottle,
        Family::Bowl,
        Family::Polytope,
        Family::Prism,
    ];
    /// The families of synth-v1's procedural training objects: the first nine, in this order
    /// (fixed: the preset depends on it).
    pub const SYNTH_V1: &[Family] = Family::ALL.split_at(9).0;

    pub fn parse(name: &str) -> Option<Family> {
        Family::ALL.into_iter().find(|f| f.name() == name)
    }

    pub fn name(self) -> &'static str {
        match self {
            Family::Box => "box",
            Family::Cylinder => "cylinder",
            Family::Ellipsoid => "ellipsoid",
            Family::Cone => "cone",
            Family::Capsule => "capsule",
            Family::Torus => "torus",
            Family::Mug => "mug",
            Family::Bottle => "bottle",
            Family::Bowl => "bowl",
            Family::Polytope => "polytope",
            Family::Prism => "prism",
        }
    }

    /// A member of the family with sizes drawn from `seed` (graspable: the smallest dimension
    /// stays under the gripper's 10 cm opening).
    pub fn generate(self, seed: u64) -> Mesh {
        let mut r = Rng::new(seed ^ (self as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let m = match self {
            Family::Box => procedural::cuboid(
                r.range(0.03, 0.09),
                r.range(0.03, 0.12),
                r.range(0.02, 0.12),
            ),
            Family::Cylinder => procedural::cylinder(r.range(0.02, 0.045), r.range(0.05, 0.18), 32),
            Family::Ellipsoid => procedural::ellipsoid(
                r.range(0.02, 0.045),
                r.range(0.025, 0.05),
                r.range(0.02, 0.06),
                24,
            ),
            Family::Cone => procedural::cone(r.range(0.025, 0.05), r.range(0.05, 0.14), 32),
            Family::Capsule => procedural::capsule(r.range(0.015, 0.035), r.range(0.03, 0.10), 24),
            Family::Torus => procedural::torus(r.range(0.03, 0.05), r.range(0.01, 0.02), 32, 16),
            Family::Mug => procedural::mug(
                r.range(0.035, 0.05),
                r.range(0.07, 0.11),
                r.range(0.004, 0.007),
                32,
            ),
            Family::Bottle => procedural::bottle(
                r.range(0.025, 0.04),
                r.range(0.12, 0.22),
                r.range(0.01, 0.016),
                32,
            ),
            Family::Bowl => procedural::bowl(r.range(0.06, 0.09), r.range(0.04, 0.07), 0.005, 32),
            Family::Polytope => {
                let semi = [
                    r.range(0.02, 0.045),
                    r.range(0.025, 0.06),
                    r.range(0.02, 0.06),
                ];
                let n = 6 + r.below(9);
                let pts: Vec<[f32; 3]> = (0..n)
                    .map(|_| {
                        let d = [r.normal(), r.normal(), r.normal()];
                        let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
                        [0, 1, 2].map(|k| semi[k] * d[k] / l)
                    })
                    .collect();
                // A degenerate draw (all points near a plane) falls back to a box.
                procedural::convex_polytope(&pts)
                    .unwrap_or_else(|| procedural::cuboid(semi[0], semi[1], semi[2]))
            }
            Family::Prism => {
                let n = 5 + r.below(6);
                let (outer, inner) = (r.range(0.025, 0.05), r.range(0.4, 0.9));
                let radii: Vec<f32> = (0..2 * n)
                    .map(|i| outer * if i % 2 == 0 { r.range(0.8, 1.0) } else { inner })
                    .collect();
                procedural::star_prism(&radii, r.range(0.02, 0.09))
            }
        };
        m.centered()
    }
}

impl Mesh {
    /// The mesh translated so its bounding box is centred on the origin.
    pub fn centered(mut self) -> Mesh {
        let (lo, hi) = self.aabb();
        let c = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
        for v in &mut self.vertices {
            for k in 0..3 {
                v[k] -= c[k];
            }
        }
        self
    }
}

/// Mesh constructors with explicit sizes (metres). All are closed and outward-oriented.
pub mod procedural {
    use super::*;

    /// Box with full side lengths, centred on the origin.
    pub fn cuboid(sx: f32, sy: f32, sz: f32) -> Mesh {
        let (x, y, z) = (0.5 * sx, 0.5 * sy, 0.5 * sz);
        let vertices = vec![
            [-x, -y, -z],
            [x, -y, -z],
            [x, y, -z],
            [-x, y, -z],
            [-x, -y, z],
            [x, -y, z],
            [x, y, z],
            [-x, y, z],
        ];
        let triangles = vec![
            [0, 2, 1],
            [0, 3, 2], // bottom (−z)
            [4, 5, 6],
            [4, 6, 7], // top (+z)
            [0, 1, 5],
            [0, 5, 4], // −y
            [2, 3, 7],
            [2, 7, 6], // +y
            [1, 2, 6],
            [1, 6, 5], // +x
            [3, 0, 4],
            [3, 4, 7], // −x
        ];
        Mesh {
            vertices,
            triangles,
        }
    }

    /// Surface of revolution about z of a profile `(r, z)` that starts and ends on the axis
    /// (r = 0) and runs so that the solid lies to its right seen from +φ (i.e. upwards on an
    /// outer wall). Points with r = 0 become single pole vertices.
    pub fn revolve(profile: &[(f32, f32)], segments: usize) -> Mesh {
        let mut m = Mesh::default();
        // Vertex ring index of each profile point.
        let mut rings: Vec<Vec<u32>> = Vec::with_capacity(profile.len());
        for &(r, z) in profile {
            if r <= 1e-9 {
                m.vertices.push([0.0, 0.0, z]);
                rings.push(vec![m.vertices.len() as u32 - 1; segments]);
            } else {
                let base = m.vertices.len() as u32;
                for j in 0..segments {
                    let phi = TAU * j as f32 / segments as f32;
                    m.vertices.push([r * phi.cos(), r * phi.sin(), z]);
                }
                rings.push((0..segments as u32).map(|j| base + j).collect());
            }
        }
        for i in 0..profile.len() - 1 {
            let (lo, hi) = (&rings[i], &rings[i + 1]);
            for j in 0..segments {
                let jn = (j + 1) % segments;
                let (a, b, c, d) = (lo[j], lo[jn], hi[j], hi[jn]);
                if a != b {
                    m.triangles.push([a, b, c]);
                }
                if c != d {
                    m.triangles.push([b, d, c]);
                }
            }
        }
        m
    }

    /// Convex hull of `points`, or `None` when they span no volume.
    pub fn convex_polytope(points: &[[f32; 3]]) -> Option<Mesh> {
        let cloud = Mesh {
            vertices: points.to_vec(),
            triangles: Vec::new(),
        };
        let hull = cloud.convex_hull().ok()?;
        (hull.volume_and_centroid().0 > 1e-6).then_some(hull)
    }

    /// Prism of height `h` over a polygon that is star-shaped about the z axis: vertex `i` at
    /// angle 2πi/n and radius `radii[i]`. The caps are fans from the centre.
    pub fn star_prism(radii: &[f32], h: f32) -> Mesh {
        let n = radii.len();
        let mut m = Mesh::default();
        for z in [0.0, h] {
            for (i, &rad) in radii.iter().enumerate() {
                let a = TAU * i as f32 / n as f32;
                m.vertices.push([rad * a.cos(), rad * a.sin(), z]);
            }
        }
        let (bottom, top) = (2 * n as u32, 2 * n as u32 + 1);
        m.vertices.push([0.0, 0.0, 0.0]);
        m.vertices.push([0.0, 0.0, h]);
        for i in 0..n as u32 {
            let j = (i + 1) % n as u32;
            let (a, b, c, d) = (i, j, i + n as u32, j + n as u32);
            m.triangles.push([a, b, d]);
            m.triangles.push([a, d, c]);
            m.triangles.push([bottom, j, i]);
            m.triangles.push([top, c, d]);
        }
        m
    }

    pub fn cylinder(r: f32, h: f32, segments: usize) -> Mesh {
        revolve(&[(0.0, 0.0), (r, 0.0), (r, h), (0.0, h)], segments)
    }

    pub fn cone(r: f32, h: f32, segments: usize) -> Mesh {
        revolve(&[(0.0, 0.0), (r, 0.0), (0.0, h)], segments)
    }

    /// Ellipsoid with semi-axes a, b, c.
    pub fn ellipsoid(a: f32, b: f32, c: f32, segments: usize) -> Mesh {
        let rings = segments / 2;
        let profile: Vec<(f32, f32)> = (0..=rings)
            .map(|i| {
                let t = PI * i as f32 / rings as f32; // 0 = bottom pole
                (t.sin(), -t.cos())
            })
            .collect();
        let mut m = revolve(&profile, segments);
        for v in &mut m.vertices {
            v[0] *= a;
            v[1] *= b;
            v[2] *= c;
        }
        m
    }

    /// Capsule: cylinder of radius r and straight length `len` with hemispherical caps.
    pub fn capsule(r: f32, len: f32, segments: usize) -> Mesh {
        let q = segments / 4;
        let mut profile = Vec::new();
        for i in 0..=q {
            let t = 0.5 * PI * i as f32 / q as f32;
            profile.push((r * t.sin(), -r * t.cos()));
        }
        for i in 0..=q {
            let t = 0.5 * PI * i as f32 / q as f32;
            profile.push((r * t.cos(), len + r * t.sin()));
        }
        revolve(&profile, segments)
    }

    /// Torus about z: major radius `big`, tube radius `small`.
    pub fn torus(big: f32, small: f32, seg_major: usize, seg_minor: usize) -> Mesh {
        let mut m = Mesh::default();
        for i in 0..seg_major {
            let u = TAU * i as f32 / seg_major as f32;
            for j in 0..seg_minor {
                let w = TAU * j as f32 / seg_minor as f32;
                let rr = big + small * w.cos();
                m.vertices
                    .push([rr * u.cos(), rr * u.sin(), small * w.sin()]);
            }
        }
        let id = |i: usize, j: usize| ((i % seg_major) * seg_minor + (j % seg_minor)) as u32;
        for i in 0..seg_major {
            for j in 0..seg_minor {
                let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i, j + 1), id(i + 1, j + 1));
                m.triangles.push([a, b, d]);
                m.triangles.push([a, d, c]);
            }
        }
        m
    }

    /// Open-topped cup: outer radius r, height h, wall (and bottom) thickness t.
    fn cup_profile(r: f32, h: f32, t: f32) -> Vec<(f32, f32)> {
        vec![
            (0.0, 0.0),
            (r, 0.0),
            (r, h),
            (r - t, h),
            (r - t, t),
            (0.0, t),
        ]
    }

    /// Mug: a cup with a handle (a torus embedded in the side wall, its ring in the xz plane).
    pub fn mug(r: f32, h: f32, t: f32, segments: usize) -> Mesh {
        let mut m = revolve(&cup_profile(r, h, t), segments);
        let big = 0.3 * h;
        let small = 0.09 * h;
        let handle = torus(big, small.min(0.012), segments, 12);
        // Rotate the torus's axis from z to y and put its centre on the wall at mid height.
        let pose = Pose::from_parts(
            Vector::new(r, 0.0, 0.5 * h),
            Rotation::from_rotation_x(0.5 * PI),
        );
        m.append(&handle.transformed(&pose));
        m
    }

    /// Bottle by revolution: body radius r, total height h, neck radius `neck`.
    pub fn bottle(r: f32, h: f32, neck: f32, segments: usize) -> Mesh {
        let body = 0.6 * h;
        let shoulder = 0.8 * h;
        let mut profile = vec![(0.0, 0.0), (r * 0.9, 0.0), (r, 0.01f32.min(0.1 * h))];
        profile.push((r, body));
        for i in 1..=6 {
            let s = i as f32 / 6.0;
            let rr = neck + (r - neck) * 0.5 * (1.0 + (PI * s).cos());
            profile.push((rr, body + (shoulder - body) * s));
        }
        profile.push((neck, h));
        profile.push((0.0, h));
        revolve(&profile, segments)
    }

    /// Bowl: a spherical-cap-like cup, rim radius r, height h, wall thickness t.
    pub fn bowl(r: f32, h: f32, t: f32, segments: usize) -> Mesh {
        let n = 8;
        let foot = 0.45 * r;
        let mut profile = vec![(0.0, 0.0), (foot, 0.0)];
        // Outer wall: quarter ellipse from the foot up to the rim.
        for i in 1..=n {
            let a = 0.5 * PI * i as f32 / n as f32;
            profile.push((foot + (r - foot) * a.sin(), h * (1.0 - a.cos())));
        }
        // Inner wall back down.
        for i in (0..=n).rev() {
            let a = 0.5 * PI * i as f32 / n as f32;
            let rr = (foot + (r - t - foot) * a.sin()).max(0.0);
            let z = t + (h - t) * (1.0 - a.cos());
            profile.push((rr, z));
        }
        profile.push((0.0, t));
        revolve(&profile, segments)
    }
}

/// Scale of the collision shapes of an [`Object`]. parry3d 0.31's GJK works with absolute
/// tolerances (about 1e-6) that make triangle–triangle and hull–hull answers wrong by millimetres
/// on metre-sized objects (seen: two triangles 0.8 mm apart reported intersecting, two hulls
/// 2 mm apart reported 7.9 mm apart); at ×100 (centimetres) the answers are stable. Intersection
/// tests use shapes and pose translations multiplied by this factor ([`scaled_pose`]).
pub const COLLISION_SCALE: f32 = 100.0;

/// A pose with its translation multiplied by [`COLLISION_SCALE`], for the collision shapes.
pub fn scaled_pose(p: &Pose) -> Pose {
    Pose::from_parts(p.translation * COLLISION_SCALE, p.rotation)
}

/// An object ready for scenes: its mesh, the parry3d shapes, the centre of mass and the stable
/// resting poses, all computed once.
#[derive(Clone)]
pub struct Object {
    /// File stem or `<family>_<seed>`.
    pub name: String,
    /// Where the mesh came from (`None` for procedural objects).
    pub path: Option<PathBuf>,
    pub mesh: Mesh,
    /// Triangle mesh for ray casts and exact intersection tests.
    pub shape: TriMesh,
    /// The triangle mesh scaled by [`COLLISION_SCALE`], for intersection tests.
    pub collision_shape: TriMesh,
    /// Convex hull scaled by [`COLLISION_SCALE`] (a support-map shape: GJK tests, containment
    /// included).
    pub collision_hull: ConvexPolyhedron,
    pub center_of_mass: [f32; 3],
    /// Most probable first; never empty.
    pub stable_poses: Vec<StablePose>,
}

impl std::fmt::Debug for Object {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Object")
            .field("name", &self.name)
            .field("triangles", &self.mesh.triangles.len())
            .field("stable_poses", &self.stable_poses.len())
            .finish()
    }
}

impl Object {
    pub fn new(name: impl Into<String>, mesh: Mesh) -> Result<Object> {
        let name = name.into();
        let shape = mesh.to_trimesh().with_context(|| name.clone())?;
        let scaled = Mesh {
            vertices: mesh
                .vertices
                .iter()
                .map(|p| p.map(|x| x * COLLISION_SCALE))
                .collect(),
            triangles: mesh.triangles.clone(),
        };
        let collision_shape = scaled.to_trimesh().with_context(|| name.clone())?;
        let pts: Vec<Vector> = scaled.vertices.iter().map(|&p| v3(p)).collect();
        let collision_hull = ConvexPolyhedron::from_convex_hull(&pts)
            .with_context(|| format!("{name}: degenerate convex hull"))?;
        let center_of_mass = mesh.center_of_mass();
        let stable_poses = stable::stable_poses(&mesh, center_of_mass)
            .with_context(|| format!("stable poses of {name}"))?;
        Ok(Object {
            name,
            path: None,
            mesh,
            shape,
            collision_shape,
            collision_hull,
            center_of_mass,
            stable_poses,
        })
    }

    pub fn load(path: &Path) -> Result<Object> {
        let mesh = Mesh::load(path)?;
        let name = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("object")
            .to_string();
        let mut o = Object::new(name, mesh).with_context(|| path.display().to_string())?;
        o.path = Some(path.to_path_buf());
        Ok(o)
    }

    /// A procedural object named `<family>_<seed>`.
    pub fn procedural(family: Family, seed: u64) -> Result<Object> {
        Object::new(format!("{}_{seed}", family.name()), family.generate(seed))
    }
}

/// A list of objects; a scene refers to objects by their index here.
#[derive(Debug, Clone, Default)]
pub struct ObjectSet {
    pub objects: Vec<Object>,
}

impl ObjectSet {
    /// Mesh files (`.obj`, `.ply`) directly in `dir`, sorted by file name. With `limit`, only
    /// the first `limit` of them.
    pub fn mesh_files(dir: &Path, limit: Option<usize>) -> Result<Vec<PathBuf>> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("listing {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_file()
                    && matches!(
                        p.extension()
                            .and_then(|e| e.to_str())
                            .map(|e| e.to_ascii_lowercase())
                            .as_deref(),
                        Some("obj") | Some("ply")
                    )
            })
            .collect();
        files.sort();
        if let Some(n) = limit {
            files.truncate(n);
        }
        Ok(files)
    }

    /// Loads the given mesh files in parallel (order kept).
    pub fn load_files(files: &[PathBuf]) -> Result<ObjectSet> {
        use rayon::prelude::*;
        let objects = files
            .par_iter()
            .map(|p| Object::load(p))
            .collect::<Result<Vec<_>>>()?;
        Ok(ObjectSet { objects })
    }

    /// Loads every mesh directly in `dir` (see [`ObjectSet::mesh_files`]).
    pub fn load_dir(dir: &Path) -> Result<ObjectSet> {
        Self::load_files(&Self::mesh_files(dir, None)?)
    }

    /// `count` procedural objects cycling through `families`, object k seeded by `seed + k`.
    pub fn procedural(families: &[Family], count: usize, seed: u64) -> Result<ObjectSet> {
        ensure!(
            count == 0 || !families.is_empty(),
            "no families to draw from"
        );
        let objects = (0..count)
            .map(|k| Object::procedural(families[k % families.len()], seed.wrapping_add(k as u64)))
            .collect::<Result<Vec<_>>>()?;
        Ok(ObjectSet { objects })
    }

    pub fn push(&mut self, o: Object) {
        self.objects.push(o);
    }

    pub fn extend(&mut self, other: ObjectSet) {
        self.objects.extend(other.objects);
    }

    pub fn len(&self) -> usize {
        self.objects.len()
    }

    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
    }
}

impl std::ops::Index<usize> for ObjectSet {
    type Output = Object;
    fn index(&self, i: usize) -> &Object {
        &self.objects[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn parses_quads_and_slashes() {
        let m = Mesh::parse_obj("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1/1 2/2/2 3/3/3 -1\n")
            .unwrap();
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    }

    fn ply_header(format: &str, nv: usize, nf: usize) -> String {
        format!(
            "ply\nformat {format} 1.0\ncomment test\nelement vertex {nv}\nproperty float x\n\
             property float y\nproperty float z\nproperty uchar red\nelement face {nf}\n\
             property list uchar int vertex_indices\nelement extra 1\nproperty short q\nend_header\n"
        )
    }

    #[test]
    fn parses_ply_ascii_and_binary() {
        let quad = [[0f32, 0., 0.], [1., 0., 0.], [1., 1., 0.], [0., 1., 0.]];
        let mut ascii = ply_header("ascii", 4, 1);
        for v in &quad {
            ascii += &format!("{} {} {} 255\n", v[0], v[1], v[2]);
        }
        ascii += "4 0 1 2 3\n7\n";
        let a = Mesh::parse_ply(ascii.as_bytes()).unwrap();
        assert_eq!(a.vertices, quad.to_vec());
        assert_eq!(a.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        for (fmt, le) in [("binary_little_endian", true), ("binary_big_endian", false)] {
            let mut b = ply_header(fmt, 4, 1).into_bytes();
            for v in &quad {
                for x in v {
                    b.extend(if le { x.to_le_bytes() } else { x.to_be_bytes() });
                }
                b.push(255);
            }
            b.push(4);
            for i in 0..4i32 {
                b.extend(if le { i.to_le_bytes() } else { i.to_be_bytes() });
            }
            b.extend(if le {
                7i16.to_le_bytes()
            } else {
                7i16.to_be_bytes()
            });
            assert_eq!(Mesh::parse_ply(&b).unwrap(), a, "{fmt}");
        }
        assert!(Mesh::parse_ply(b"ply\nformat ascii 1.0\nend_header\n").is_err());
    }

    #[test]
    fn procedural_families_are_closed_and_outward() {
        for f in Family::ALL {
            // The random-shape families get more draws: their topology varies with the seed.
            let seeds = if matches!(f, Family::Polytope | Family::Prism) {
                40
            } else {
                3
            };
            for seed in 0..seeds {
                let m = f.generate(seed);
                assert_eq!(m.open_edge_fraction(), 0.0, "{f:?} is not closed");
                let (vol, _) = m.volume_and_centroid();
                assert!(vol > 1e-6, "{f:?} volume {vol}");
                let (lo, hi) = m.aabb();
                let min_side = (0..3).map(|k| hi[k] - lo[k]).fold(f32::MAX, f32::min);
                assert!(min_side < 0.1, "{f:?} too big to grasp");
                let o = Object::new(f.name(), m).unwrap();
                assert!(!o.stable_poses.is_empty());
            }
        }
        // A cylinder stands on either end or rolls on its side: the ends are stable faces.
        let c = Object::new("c", procedural::cylinder(0.03, 0.1, 32)).unwrap();
        let ends = c
            .stable_poses
            .iter()
            .filter(|s| s.normal[2].abs() > 0.99)
            .count();
        assert_eq!(ends, 2);
        // A sphere's centre of mass is its centre.
        let s = procedural::ellipsoid(0.04, 0.04, 0.04, 32);
        let com = s.center_of_mass();
        assert!(com.iter().all(|x| x.abs() < 1e-4), "{com:?}");
    }
}

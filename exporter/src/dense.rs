//! Dense grasp labels per object (GraspNet-1Billion semantics, spec/graspnet.md §3, §4.5), scene
//! collision of label grasps (§4.6), and the lazy collision pass that economic labels need.
//!
//! **Grasps.** For each label point `p` (sampled on the surface, object frame) and each view `v`,
//! angle class `a`, depth class `d`, the gripper frame is `R = view_rotation(v, angle_of_class(a))`
//! (columns: x = approach = −template view, y = closing axis, z = x × y) with origin `p`, as in
//! graspnetAPI `loadGrasp`.
//!
//! **Contacts.** The jaws close along the fingertip line `p + depth·x + s·y` (spec §3.1). Each jaw
//! starts at `|s| = MAX_WIDTH / 2` and travels to the centre (`s = 0`, like dex-net's
//! `close_fingers` with min width 0); its contact is the first surface it enters (a ray cast with
//! parry3d; a first hit on a back face means the jaw started inside the object: no contact). No
//! contact on either jaw → μ = −1.
//!
//! **Width.** `2 · max(|s₁|, |s₂|)`: the symmetric opening that clears both contacts, because the
//! evaluator (and a robot) places the fingers at `±width/2` about the grasp point. With the jaws
//! starting at ±MAX_WIDTH/2 every width is ≤ 0.1 m. No extra margin is added to the stored width;
//! the finger boxes of the collision tests sit `FINGER_CLEARANCE` outside `±width/2` so that a
//! finger resting on its contact face does not count as a collision. Widths are rounded to 10 µm
//! (the storage unit, so cached and fresh labels are identical).
//!
//! **Friction.** The Nguyen antipodal test of dex-net (spec §3.6) with face normals:
//! `α_i = acos(|n_i · y|)`; μ = the smallest of {0.1, …, 1.0} with `max(α₁, α₂) ≤ atan(μ)`, else −1.
//!
//! **Self-collision.** The evaluator's gripper (runtime `gripper::eval`: 1 cm fingers from 2 cm
//! behind the grasp point to the fingertips, 1 cm palm behind that, 2 cm high) as three cuboids,
//! tested against the object's own mesh (parry3d `intersection_test`, allocation-free); a collision
//! sets μ = −1 (GraspNet keeps a separate self-collision mask that no consumer uses, §4.7).
//!
//! **Scene collision.** The same cuboids against every other object of the scene and the table
//! (the half-space z < 0 of the table frame).
//!
//! **Lazy collision.** Economic labels and point graspness only depend on some grasps'
//! collisions ([`lazy_point`]): every grasp with `0 < μ ≤ 0.8` (point graspness counts them),
//! then, through E1's `economic::point_labels_lazy`, the grasps of a view in score order until
//! the first free one. The brute-force reference ([`SceneCollider::dense_collision`], then
//! `economic::economic_labels`) gives the same labels.

use crate::economic::{self, PointLabels};
use crate::labels::{
    dense_index, DenseLabels, SceneCollision, GRASPS_PER_POINT, NUM_ANGLES, NUM_DEPTHS, NUM_VIEWS,
};
use crate::mesh::Mesh;
use crate::scene::rng::Rng;
use anyhow::{bail, Context, Result};
use econgrasp_runtime::gripper::{angle_of_class, depth_of_class, eval as egrip, MAX_WIDTH};
use econgrasp_runtime::views::view_rotation;
use indicatif::{ProgressBar, ProgressStyle};
use parry3d::bounding_volume::Aabb;
use parry3d::math::{Mat3, Pose, Vector};
use parry3d::query::{intersection_test, Ray, RayCast};
use parry3d::shape::{Cuboid, FeatureId, TriMesh};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Number of friction classes: μ = k / 10, k = 1..=10.
pub const FRICTION_CLASSES: usize = 10;
/// Gap between a contact face and the finger box in collision tests (m).
pub const FINGER_CLEARANCE: f32 = 0.001;
/// Width storage unit (m).
pub const WIDTH_UNIT: f32 = 1e-5;
/// Bumped whenever the label semantics change, so stale caches are not reused.
pub const LABEL_VERSION: u32 = 1;

/// Friction coefficient of class `k` (1..=10), exactly the f32 nearest to k/10.
#[inline]
pub fn mu_of_class(k: usize) -> f32 {
    k as f32 / 10.0
}

/// Radius around a label point that contains the gripper of every label grasp with width ≤ 0.1.
fn gripper_reach() -> f32 {
    let x = (egrip::DEPTH_BASE + egrip::FINGER_WIDTH).max(depth_of_class(NUM_DEPTHS - 1));
    let y = MAX_WIDTH / 2.0 + egrip::FINGER_WIDTH;
    let z = egrip::HEIGHT / 2.0;
    (x * x + y * y + z * z).sqrt() + 1e-4
}

/// The 300 × 12 label rotations (column-major glam matrices), computed once.
fn rotations() -> &'static [Mat3] {
    static R: OnceLock<Vec<Mat3>> = OnceLock::new();
    R.get_or_init(|| {
        let mut out = Vec::with_capacity(NUM_VIEWS * NUM_ANGLES);
        for v in 0..NUM_VIEWS {
            for a in 0..NUM_ANGLES {
                out.push(mat_from_row_major(&view_rotation(v, angle_of_class(a))));
            }
        }
        out
    })
}

/// Gripper frame of label grasp (view, angle) in the object frame.
#[inline]
pub fn label_rotation(v: usize, a: usize) -> Mat3 {
    rotations()[v * NUM_ANGLES + a]
}

/// Row-major 3×3 to glam (column-major).
pub fn mat_from_row_major(r: &[f32; 9]) -> Mat3 {
    Mat3::from_cols(
        Vector::new(r[0], r[3], r[6]),
        Vector::new(r[1], r[4], r[7]),
        Vector::new(r[2], r[5], r[8]),
    )
}

/// An object prepared for label queries: its mesh as a parry3d TriMesh (outward winding).
pub struct LabelObject {
    pub trimesh: TriMesh,
    /// Hash of the mesh geometry (cache key).
    pub hash: u64,
}

impl LabelObject {
    /// Builds the TriMesh, dropping degenerate triangles and flipping the winding if the signed
    /// volume is negative (contacts are found by entering front faces).
    pub fn new(mesh: &Mesh) -> Result<Self> {
        let hash = mesh_hash(mesh);
        let v: Vec<Vector> = mesh
            .vertices
            .iter()
            .map(|p| Vector::new(p[0], p[1], p[2]))
            .collect();
        let mut tris = Vec::with_capacity(mesh.triangles.len());
        let mut vol = 0f64;
        for t in &mesh.triangles {
            let (a, b, c) = (v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]);
            if (b - a).cross(c - a).length_squared() <= 1e-20 {
                continue;
            }
            vol += a.as_dvec3().dot(b.as_dvec3().cross(c.as_dvec3()));
            tris.push(*t);
        }
        if tris.is_empty() {
            bail!("mesh has no non-degenerate triangles");
        }
        if vol < 0.0 {
            for t in &mut tris {
                t.swap(1, 2);
            }
        }
        let trimesh = TriMesh::new(v, tris).map_err(|e| anyhow::anyhow!("trimesh: {e:?}"))?;
        Ok(LabelObject { trimesh, hash })
    }

    pub fn local_aabb(&self) -> Aabb {
        self.trimesh.local_aabb()
    }
}

/// FNV-1a over the mesh's vertex and index bytes.
pub fn mesh_hash(mesh: &Mesh) -> u64 {
    let mut h = Fnv::new();
    for p in &mesh.vertices {
        for c in p {
            h.write(&c.to_le_bytes());
        }
    }
    for t in &mesh.triangles {
        for i in t {
            h.write(&i.to_le_bytes());
        }
    }
    h.0
}

struct Fnv(u64);
impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn write(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x100_0000_01b3);
        }
    }
}

/// Grasp points on the surface: area-weighted random samples (8 per spacing² of area), thinned
/// by dart throwing: a sample is kept when no kept point lies closer than `spacing` (Poisson-disk
/// like; about 0.7 · area / spacing² points).
pub fn sample_points(mesh: &Mesh, spacing: f32, seed: u64) -> Vec<[f32; 3]> {
    let v = &mesh.vertices;
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0f64;
    for t in &mesh.triangles {
        let (a, b, c) = (
            Vector::from(v[t[0] as usize]),
            Vector::from(v[t[1] as usize]),
            Vector::from(v[t[2] as usize]),
        );
        total += 0.5 * (b - a).cross(c - a).length() as f64;
        cdf.push(total);
    }
    if total <= 0.0 || spacing <= 0.0 {
        return Vec::new();
    }
    let n = ((total / (spacing as f64 * spacing as f64)) * 8.0).ceil() as usize;
    let mut rng = Rng::new(seed ^ 0x5eed_9a5b);
    let mut cells: std::collections::HashMap<(i32, i32, i32), Vec<usize>> =
        std::collections::HashMap::new();
    let mut out = Vec::new();
    for _ in 0..n {
        let r = rng.uniform() as f64 * total;
        let ti = cdf.partition_point(|&c| c < r).min(cdf.len() - 1);
        let t = mesh.triangles[ti];
        let (mut u, mut w) = (rng.uniform(), rng.uniform());
        if u + w > 1.0 {
            u = 1.0 - u;
            w = 1.0 - w;
        }
        let (a, b, c) = (
            Vector::from(v[t[0] as usize]),
            Vector::from(v[t[1] as usize]),
            Vector::from(v[t[2] as usize]),
        );
        let p = a + (b - a) * u + (c - a) * w;
        let cell = |q: Vector| {
            (
                (q.x / spacing).floor() as i32,
                (q.y / spacing).floor() as i32,
                (q.z / spacing).floor() as i32,
            )
        };
        let key = cell(p);
        let mut near = false;
        'scan: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(list) = cells.get(&(key.0 + dx, key.1 + dy, key.2 + dz)) {
                        let list: &Vec<usize> = list;
                        if list.iter().any(|&i| {
                            (Vector::from(out[i]) - p).length_squared() < spacing * spacing
                        }) {
                            near = true;
                            break 'scan;
                        }
                    }
                }
            }
        }
        if !near {
            cells.entry(key).or_default().push(out.len());
            out.push(p.to_array());
        }
    }
    out
}

/// The three gripper cuboids (centre and half extents in the gripper frame) for width `w` and
/// depth `d`: left finger, right finger, palm (runtime `gripper::eval` geometry).
pub fn gripper_boxes(w: f32, d: f32) -> [(Vector, Vector); 3] {
    let db = egrip::DEPTH_BASE;
    let fw = egrip::FINGER_WIDTH;
    let hz = egrip::HEIGHT / 2.0;
    let fx = (d - db) / 2.0;
    let hx = (d + db) / 2.0;
    let hy = (fw - FINGER_CLEARANCE) / 2.0;
    let cy = w / 2.0 + FINGER_CLEARANCE + hy;
    [
        (Vector::new(fx, -cy, 0.0), Vector::new(hx, hy, hz)),
        (Vector::new(fx, cy, 0.0), Vector::new(hx, hy, hz)),
        (
            Vector::new(-db - fw / 2.0, 0.0, 0.0),
            Vector::new(fw / 2.0, w / 2.0 + fw, hz),
        ),
    ]
}

/// Pose (in the frame of `rot`/`point`) of a gripper box.
#[inline]
fn box_pose(point: Vector, rot: &Mat3, centre: Vector) -> Pose {
    Pose::from_parts(
        point + *rot * centre,
        parry3d::math::Rotation::from_mat3(rot),
    )
}

/// Does the gripper at (`point`, `rot`, width, depth), in the frame of `shape_pose`'s parent,
/// intersect `mesh` placed at `shape_pose`?
#[inline]
fn gripper_hits_mesh(
    point: Vector,
    rot: &Mat3,
    w: f32,
    d: f32,
    mesh: &TriMesh,
    shape_pose: &Pose,
) -> bool {
    gripper_boxes(w, d).iter().any(|(c, h)| {
        let pose = box_pose(point, rot, *c);
        intersection_test(&pose, &Cuboid::new(*h), shape_pose, mesh)
            .map(|s| s.intersecting)
            .unwrap_or(true)
    })
}

/// Does the gripper (table frame) reach below the table top z = 0?
#[inline]
fn gripper_hits_table(point: Vector, rot: &Mat3, w: f32, d: f32) -> bool {
    let row = Vector::new(rot.x_axis.z, rot.y_axis.z, rot.z_axis.z);
    gripper_boxes(w, d).iter().any(|(c, h)| {
        let cz = point.z + row.dot(*c);
        let ext = row.x.abs() * h.x + row.y.abs() * h.y + row.z.abs() * h.z;
        cz - ext < 0.0
    })
}

/// One label grasp: minimum friction class (μ, or −1) and width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspLabel {
    pub mu: f32,
    pub width: f32,
}

/// First surface a jaw enters travelling from `origin` along `dir` for up to `len`: the distance
/// travelled and the face normal; `None` if nothing is hit or the first hit is a back face.
#[inline]
fn jaw_contact(mesh: &TriMesh, origin: Vector, dir: Vector, len: f32) -> Option<(f32, Vector)> {
    let hit = mesh.cast_local_ray_and_get_normal(&Ray::new(origin, dir), len, false)?;
    if hit.feature != FeatureId::Face(0) {
        return None;
    }
    Some((hit.time_of_impact, hit.normal))
}

/// Labels one grasp of `obj` (object frame): gripper at `point` with rotation `rot`, fingertips
/// at `depth` along the approach axis. Self-collision is included (→ μ = −1).
pub fn label_grasp(obj: &LabelObject, point: Vector, rot: &Mat3, depth: f32) -> GraspLabel {
    let x = rot.x_axis;
    let y = rot.y_axis;
    let c = point + x * depth;
    let half = MAX_WIDTH / 2.0;
    let m = &obj.trimesh;
    let (Some((t1, n1)), Some((t2, n2))) = (
        jaw_contact(m, c - y * half, y, half),
        jaw_contact(m, c + y * half, -y, half),
    ) else {
        return GraspLabel {
            mu: -1.0,
            width: 0.0,
        };
    };
    let s = (half - t1).max(half - t2).max(0.0);
    let width = ((2.0 * s) / WIDTH_UNIT).round() * WIDTH_UNIT;
    let cosmin = (n1.dot(y).abs() / n1.length()).min(n2.dot(y).abs() / n2.length());
    let mut mu = -1.0;
    for k in 1..=FRICTION_CLASSES {
        let m = mu_of_class(k);
        if cosmin >= 1.0 / (1.0 + m * m).sqrt() {
            mu = m;
            break;
        }
    }
    if mu > 0.0 && gripper_hits_mesh(point, rot, width, depth, m, &Pose::IDENTITY) {
        mu = -1.0;
    }
    GraspLabel { mu, width }
}

/// Fills the 14,400 labels of one point (`scores`/`widths` slices of that length).
pub fn label_point(obj: &LabelObject, point: [f32; 3], scores: &mut [f32], widths: &mut [f32]) {
    let p = Vector::from(point);
    for v in 0..NUM_VIEWS {
        for a in 0..NUM_ANGLES {
            let rot = label_rotation(v, a);
            for d in 0..NUM_DEPTHS {
                let g = label_grasp(obj, p, &rot, depth_of_class(d));
                let i = dense_index(0, v, a, d);
                scores[i] = g.mu;
                widths[i] = g.width;
            }
        }
    }
}

/// Parameters of dense label generation (part of the cache key).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DenseParams {
    /// Grasp point spacing on the surface (m).
    pub spacing: f32,
    /// Seed of the point sampling.
    pub seed: u64,
}

impl Default for DenseParams {
    fn default() -> Self {
        DenseParams {
            spacing: 0.005,
            seed: 0,
        }
    }
}

impl DenseParams {
    /// Cache key of an object's labels under these parameters.
    pub fn key(&self, mesh_hash: u64) -> u64 {
        let mut h = Fnv::new();
        h.write(&mesh_hash.to_le_bytes());
        h.write(&self.spacing.to_le_bytes());
        h.write(&self.seed.to_le_bytes());
        h.write(&LABEL_VERSION.to_le_bytes());
        h.0
    }
}

/// A progress bar on stderr with rate and time left (hidden when `show` is false).
pub fn progress_bar(len: u64, what: &str, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} ({per_sec}, {eta} left)",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_message(what.to_string());
    pb
}

/// Dense labels of `obj` at the given points, in parallel over points.
pub fn dense_labels_at(obj: &LabelObject, points: Vec<[f32; 3]>, pb: &ProgressBar) -> DenseLabels {
    let n = points.len();
    let mut scores = vec![0f32; n * GRASPS_PER_POINT];
    let mut widths = vec![0f32; n * GRASPS_PER_POINT];
    scores
        .par_chunks_mut(GRASPS_PER_POINT)
        .zip(widths.par_chunks_mut(GRASPS_PER_POINT))
        .zip(points.par_iter())
        .for_each(|((s, w), p)| {
            label_point(obj, *p, s, w);
            pb.inc(1);
        });
    DenseLabels {
        points,
        scores,
        widths,
    }
}

/// Dense labels of a mesh: sample points, label them; reuse `cache_dir/dense-<key>.safetensors`
/// when present and write it otherwise.
pub fn dense_labels(
    mesh: &Mesh,
    params: &DenseParams,
    cache_dir: Option<&Path>,
    progress: bool,
    name: &str,
) -> Result<DenseLabels> {
    let obj = LabelObject::new(mesh)?;
    let path = cache_dir.map(|d| cache_path(d, params.key(obj.hash)));
    if let Some(p) = &path {
        if p.exists() {
            if let Ok(l) = crate::dataset::read_dense(p) {
                return Ok(l);
            }
        }
    }
    let points = sample_points(mesh, params.spacing, params.seed);
    let pb = progress_bar(points.len() as u64, &format!("labels {name}"), progress);
    let labels = dense_labels_at(&obj, points, &pb);
    pb.finish_and_clear();
    if let Some(p) = &path {
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        let tmp = p.with_extension("tmp");
        crate::dataset::write_dense(&tmp, &labels)?;
        std::fs::rename(&tmp, p)?;
    }
    Ok(labels)
}

/// File of an object's cached dense labels.
pub fn cache_path(dir: &Path, key: u64) -> PathBuf {
    dir.join(format!("dense-{key:016x}.safetensors"))
}

// ---------------------------------------------------------------------------------------------
// Scene collision

/// An object placed in a scene: its geometry and its pose (object → table frame).
pub struct Placed<'a> {
    pub object: &'a LabelObject,
    pub pose: Pose,
}

/// Collision queries of label grasps against a scene (all objects and the table z < 0).
pub struct SceneCollider<'a> {
    objects: Vec<(&'a TriMesh, Pose, Aabb)>,
    reach: f32,
}

/// Gripper geometry of one label grasp in the table frame, prepared for collision tests.
struct PointContext {
    /// Label point in the table frame.
    point: Vector,
    /// Object rotation (object → table).
    rot: Mat3,
    /// Candidate objects (index into the scene) whose AABB is within reach, excluding the owner.
    near: Vec<usize>,
    table_near: bool,
}

impl<'a> SceneCollider<'a> {
    pub fn new(placed: &[Placed<'a>]) -> Self {
        let objects = placed
            .iter()
            .map(|p| (&p.object.trimesh, p.pose, p.object.trimesh.aabb(&p.pose)))
            .collect();
        SceneCollider {
            objects,
            reach: gripper_reach(),
        }
    }

    fn context(&self, owner: usize, point: [f32; 3]) -> PointContext {
        let pose = self.objects[owner].1;
        let pt = pose.transform_point(Vector::from(point));
        let near = (0..self.objects.len())
            .filter(|&j| j != owner)
            .filter(|&j| {
                let b = &self.objects[j].2;
                let q = pt.clamp(b.mins, b.maxs);
                (q - pt).length() <= self.reach
            })
            .collect();
        PointContext {
            point: pt,
            rot: Mat3::from_quat(pose.rotation),
            near,
            table_near: pt.z < self.reach,
        }
    }

    /// Does the grasp (v, a, d) of a label point (context) with width `w` collide in the scene?
    fn collides(&self, ctx: &PointContext, v: usize, a: usize, d: usize, w: f32) -> bool {
        if ctx.near.is_empty() && !ctx.table_near {
            return false;
        }
        let rot = ctx.rot * label_rotation(v, a);
        let depth = depth_of_class(d);
        if ctx.table_near && gripper_hits_table(ctx.point, &rot, w, depth) {
            return true;
        }
        ctx.near.iter().any(|&j| {
            let (m, pose, _) = &self.objects[j];
            gripper_hits_mesh(ctx.point, &rot, w, depth, m, pose)
        })
    }

    /// Collision of one grasp of object `owner` given in the object frame (tests, tools).
    pub fn grasp_collides(
        &self,
        owner: usize,
        point: [f32; 3],
        v: usize,
        a: usize,
        d: usize,
        w: f32,
    ) -> bool {
        let ctx = self.context(owner, point);
        self.collides(&ctx, v, a, d, w)
    }

    /// The full scene-collision table of object `owner` (the brute-force reference and the
    /// `--dense` output). Grasps with μ ≤ 0 are not tested and left `false` (no consumer reads
    /// them: they are invalid whatever their collision).
    pub fn dense_collision(&self, owner: usize, labels: &DenseLabels) -> SceneCollision {
        let mut out = vec![false; labels.scores.len()];
        out.par_chunks_mut(GRASPS_PER_POINT)
            .enumerate()
            .for_each(|(p, row)| {
                let ctx = self.context(owner, labels.points[p]);
                let base = p * GRASPS_PER_POINT;
                for (k, c) in row.iter_mut().enumerate() {
                    if labels.scores[base + k] > 0.0 {
                        let (v, a, d) = split_index(k);
                        *c = self.collides(&ctx, v, a, d, labels.widths[base + k]);
                    }
                }
            });
        out
    }

    /// Economic labels and label-point graspness of object `owner`, testing collisions lazily
    /// (see [`lazy_point`]).
    pub fn lazy_object(&self, owner: usize, labels: &DenseLabels) -> LazyObject {
        let res: Vec<(Option<PointLabels>, f64, u64)> = (0..labels.num_points())
            .into_par_iter()
            .map(|p| {
                let ctx = self.context(owner, labels.points[p]);
                let base = p * GRASPS_PER_POINT;
                let r = base..base + GRASPS_PER_POINT;
                lazy_point(&labels.scores[r.clone()], &labels.widths[r], |k| {
                    let (v, a, d) = split_index(k);
                    self.collides(&ctx, v, a, d, labels.widths[base + k])
                })
            })
            .collect();
        let mut out = LazyObject {
            per_point: Vec::with_capacity(res.len()),
            graspness: Vec::with_capacity(res.len()),
            tested: 0,
        };
        for (l, g, t) in res {
            out.per_point.push(l);
            out.graspness.push(g);
            out.tested += t;
        }
        out
    }
}

/// Result of the lazy pass over one object of a scene.
pub struct LazyObject {
    /// Economic labels per label point (`None`: pruned), as [`economic::point_labels`] gives.
    pub per_point: Vec<Option<PointLabels>>,
    /// Point graspness of each label point (as [`economic::label_point_graspness`] gives).
    pub graspness: Vec<f64>,
    /// Number of scene-collision tests made.
    pub tested: u64,
}

/// (view, angle, depth) of a within-point flat index.
#[inline]
pub fn split_index(k: usize) -> (usize, usize, usize) {
    let d = k % NUM_DEPTHS;
    let a = (k / NUM_DEPTHS) % NUM_ANGLES;
    let v = k / (NUM_DEPTHS * NUM_ANGLES);
    (v, a, d)
}

/// The lazy pass for one label point (`scores`, `widths` of its 14,400 grasps): economic
/// labels, point graspness, number of collision tests made with `collides(k)`.
///
/// Point graspness counts collision-free grasps with `0 < μ ≤ 0.8` (the widest of the three
/// thresholds: pruning 0.4, view graspness 0.6, point graspness 0.8), so every such grasp is
/// tested first. The economic rules are then E1's [`economic::point_labels_lazy`], which asks
/// only where the answer can change (in practice: the best grasp of views whose tested grasps
/// are all colliding, in score order until the first free one); its questions about already
/// tested grasps are answered from the cache.
pub fn lazy_point(
    scores: &[f32],
    widths: &[f32],
    mut collides: impl FnMut(usize) -> bool,
) -> (Option<PointLabels>, f64, u64) {
    // 0 = untested, 1 = free, 2 = collides.
    let mut state = [0u8; GRASPS_PER_POINT];
    let mut tested = 0u64;
    let mut free_count = 0usize;
    for k in 0..GRASPS_PER_POINT {
        let mu = scores[k];
        if mu > 0.0 && mu <= economic::POINT_GRASPNESS_MU {
            tested += 1;
            if collides(k) {
                state[k] = 2;
            } else {
                state[k] = 1;
                free_count += 1;
            }
        }
    }
    let labels = economic::point_labels_lazy(scores, widths, |k| match state[k] {
        1 => false,
        2 => true,
        _ => {
            tested += 1;
            let c = collides(k);
            state[k] = if c { 2 } else { 1 };
            c
        }
    });
    let g = free_count as f64 / GRASPS_PER_POINT as f64;
    (labels, g, tested)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Axis-aligned box mesh with outward winding.
    pub fn box_mesh(hx: f32, hy: f32, hz: f32) -> Mesh {
        let mut vertices = Vec::new();
        for i in 0..8 {
            vertices.push([
                if i & 1 == 0 { -hx } else { hx },
                if i & 2 == 0 { -hy } else { hy },
                if i & 4 == 0 { -hz } else { hz },
            ]);
        }
        let quads = [
            [0, 2, 3, 1], // z-
            [4, 5, 7, 6], // z+
            [0, 1, 5, 4], // y-
            [2, 6, 7, 3], // y+
            [0, 4, 6, 2], // x-
            [1, 3, 7, 5], // x+
        ];
        let mut triangles = Vec::new();
        for q in quads {
            triangles.push([q[0], q[1], q[2]]);
            triangles.push([q[0], q[2], q[3]]);
        }
        Mesh {
            vertices,
            triangles,
        }
    }

    /// UV sphere.
    pub fn sphere_mesh(r: f32, nu: usize, nv: usize) -> Mesh {
        let mut vertices = vec![[0.0, 0.0, r]];
        for i in 1..nv {
            let th = std::f32::consts::PI * i as f32 / nv as f32;
            for j in 0..nu {
                let ph = 2.0 * std::f32::consts::PI * j as f32 / nu as f32;
                vertices.push([
                    r * th.sin() * ph.cos(),
                    r * th.sin() * ph.sin(),
                    r * th.cos(),
                ]);
            }
        }
        vertices.push([0.0, 0.0, -r]);
        let south = (vertices.len() - 1) as u32;
        let ring = |i: usize, j: usize| (1 + (i - 1) * nu + (j % nu)) as u32;
        let mut triangles = Vec::new();
        for j in 0..nu {
            triangles.push([0, ring(1, j), ring(1, j + 1)]);
            triangles.push([south, ring(nv - 1, j + 1), ring(nv - 1, j)]);
        }
        for i in 1..nv - 1 {
            for j in 0..nu {
                let (a, b, c, d) = (
                    ring(i, j),
                    ring(i, j + 1),
                    ring(i + 1, j),
                    ring(i + 1, j + 1),
                );
                triangles.push([a, c, d]);
                triangles.push([a, d, b]);
            }
        }
        Mesh {
            vertices,
            triangles,
        }
    }

    /// Gripper frame approaching along `approach` with closing axis `closing`.
    fn frame(approach: [f32; 3], closing: [f32; 3]) -> Mat3 {
        let x = Vector::from(approach).normalize();
        let y = Vector::from(closing).normalize();
        Mat3::from_cols(x, y, x.cross(y))
    }

    #[test]
    fn box_across_parallel_faces_gets_lowest_mu() {
        let obj = LabelObject::new(&box_mesh(0.02, 0.03, 0.05)).unwrap();
        // Point on the top face, approach down, closing along x across the 4 cm.
        let g = label_grasp(
            &obj,
            Vector::new(0.0, 0.0, 0.05),
            &frame([0.0, 0.0, -1.0], [1.0, 0.0, 0.0]),
            0.02,
        );
        assert_eq!(g.mu, 0.1);
        assert!((g.width - 0.04).abs() < 1e-4, "{g:?}");
        // Off-centre point: the width clears the farther contact.
        let g = label_grasp(
            &obj,
            Vector::new(0.005, 0.0, 0.05),
            &frame([0.0, 0.0, -1.0], [1.0, 0.0, 0.0]),
            0.02,
        );
        assert_eq!(g.mu, 0.1);
        assert!((g.width - 0.05).abs() < 1e-4, "{g:?}");
    }

    #[test]
    fn closing_line_missing_the_object_is_invalid() {
        let obj = LabelObject::new(&box_mesh(0.02, 0.03, 0.05)).unwrap();
        // Approach along −z from a point beside the box: the fingertip line never meets it.
        let g = label_grasp(
            &obj,
            Vector::new(0.0, 0.2, 0.05),
            &frame([0.0, 0.0, -1.0], [1.0, 0.0, 0.0]),
            0.02,
        );
        assert_eq!(g.mu, -1.0);
        // Too wide (10 cm box side): the jaw starts inside, no contact.
        let obj = LabelObject::new(&box_mesh(0.06, 0.03, 0.05)).unwrap();
        let g = label_grasp(
            &obj,
            Vector::new(0.0, 0.0, 0.05),
            &frame([0.0, 0.0, -1.0], [1.0, 0.0, 0.0]),
            0.02,
        );
        assert_eq!(g.mu, -1.0);
    }

    #[test]
    fn sphere_through_centre_is_antipodal() {
        let r = 0.03;
        let obj = LabelObject::new(&sphere_mesh(r, 64, 32)).unwrap();
        let g = label_grasp(
            &obj,
            Vector::new(0.0, 0.0, r),
            &frame([0.0, 0.0, -1.0], [1.0, 0.3, 0.0]),
            r,
        );
        assert!(g.mu > 0.0 && g.mu <= 0.2, "{g:?}");
        assert!((g.width - 2.0 * r).abs() < 2e-3, "{g:?}");
        // Fingertips below the equator: the fingers hit the sphere's upper half.
        let g = label_grasp(
            &obj,
            Vector::new(0.0, 0.0, r),
            &frame([0.0, 0.0, -1.0], [1.0, 0.3, 0.0]),
            0.04,
        );
        assert_eq!(g.mu, -1.0, "{g:?}");
    }

    #[test]
    fn grasp_pressed_into_table_collides() {
        let obj = LabelObject::new(&box_mesh(0.02, 0.02, 0.02)).unwrap();
        // Box resting on the table.
        let placed = [Placed {
            object: &obj,
            pose: Pose::from_translation(Vector::new(0.0, 0.0, 0.02)),
        }];
        let sc = SceneCollider::new(&placed);
        // Find (view, angle) approaching straight down (−z) and one approaching up (+z).
        let mut down = None;
        let mut up = None;
        for v in 0..NUM_VIEWS {
            let x = label_rotation(v, 0).x_axis;
            if x.z < -0.99 {
                down = Some(v);
            }
            if x.z > 0.99 {
                up = Some(v);
            }
        }
        let (down, up) = (down.unwrap(), up.unwrap());
        // From the top, 2 cm deep, closing across: clear of the table.
        assert!(!sc.grasp_collides(0, [0.0, 0.0, 0.02], down, 0, 1, 0.04));
        // From the bottom face upwards: the palm is under the table top.
        assert!(sc.grasp_collides(0, [0.0, 0.0, -0.02], up, 0, 1, 0.04));
        // From the top but 4 cm deep into a 4 cm box: fingertips touch z = 0 of the table.
        assert!(sc.grasp_collides(0, [0.0, 0.0, 0.02], down, 0, 3, 0.04));
    }

    #[test]
    fn neighbour_object_collides() {
        let obj = LabelObject::new(&box_mesh(0.02, 0.02, 0.02)).unwrap();
        let placed = [
            Placed {
                object: &obj,
                pose: Pose::from_translation(Vector::new(0.0, 0.0, 0.02)),
            },
            Placed {
                object: &obj,
                pose: Pose::from_translation(Vector::new(0.045, 0.0, 0.02)),
            },
        ];
        let sc = SceneCollider::new(&placed);
        let down = (0..NUM_VIEWS)
            .find(|&v| label_rotation(v, 0).x_axis.z < -0.99)
            .unwrap();
        // Which angle closes along x (the neighbour's side)?
        let ax = (0..NUM_ANGLES)
            .max_by(|&a, &b| {
                let fa = label_rotation(down, a).y_axis.x.abs();
                let fb = label_rotation(down, b).y_axis.x.abs();
                fa.total_cmp(&fb)
            })
            .unwrap();
        let ay = (0..NUM_ANGLES)
            .max_by(|&a, &b| {
                let fa = label_rotation(down, a).y_axis.y.abs();
                let fb = label_rotation(down, b).y_axis.y.abs();
                fa.total_cmp(&fb)
            })
            .unwrap();
        assert!(sc.grasp_collides(0, [0.0, 0.0, 0.02], down, ax, 0, 0.04));
        assert!(!sc.grasp_collides(0, [0.0, 0.0, 0.02], down, ay, 0, 0.04));
    }

    #[test]
    fn sampling_is_deterministic_and_spaced() {
        let m = box_mesh(0.02, 0.03, 0.05);
        let a = sample_points(&m, 0.01, 3);
        let b = sample_points(&m, 0.01, 3);
        assert_eq!(a, b);
        // Surface area 0.0248 m²: at most about 0.7 · 248 points at 1 cm.
        assert!(a.len() > 100 && a.len() < 200, "{}", a.len());
        for (i, p) in a.iter().enumerate() {
            for q in &a[..i] {
                let d: f32 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>().sqrt();
                assert!(d >= 0.01);
            }
        }
    }

    #[test]
    fn lazy_point_matches_dense_rules_on_random_tables() {
        // Random μ/width/collision tables: the lazy pass gives E1's dense answers exactly.
        let mut rng = Rng::new(7);
        for round in 0..4 {
            let mut scores = vec![0f32; GRASPS_PER_POINT];
            let mut widths = vec![0f32; GRASPS_PER_POINT];
            let mut coll = vec![false; GRASPS_PER_POINT];
            let p_coll = [2, 3, 10, 1000][round];
            for i in 0..GRASPS_PER_POINT {
                let r = rng.next_u64() % 14;
                scores[i] = if r >= 10 {
                    -1.0
                } else {
                    mu_of_class(r as usize + 1)
                };
                widths[i] = rng.uniform() * 0.11;
                coll[i] = !rng.next_u64().is_multiple_of(p_coll);
            }
            let labels = DenseLabels {
                points: vec![[0.0; 3]],
                scores: scores.clone(),
                widths: widths.clone(),
            };
            let want = economic::object_point_labels(&labels, &coll).unwrap();
            let want_g = economic::label_point_graspness(&labels, &coll).unwrap();
            let (got, g, tested) = lazy_point(&scores, &widths, |k| coll[k]);
            assert_eq!(got, want[0], "round {round}");
            assert_eq!(g, want_g[0]);
            assert!((tested as usize) < GRASPS_PER_POINT);
        }
    }
}

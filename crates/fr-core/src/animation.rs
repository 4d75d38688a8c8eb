//! Facial animation: regions, marker training, markers → boundary → interior, retargeting.
//!
//! **Regions** ([`RegionSet`]): each a boundary loop of mesh edges and the interior vertices it
//! encloses; validated against the rest mesh (loop closed along mesh edges and simple, interior
//! enclosed, no vertex in two interiors or interior to one region and on another's boundary),
//! with mean value coordinates ([`crate::mvc`]) of every interior vertex.
//!
//! **Markers** ([`train`], [`Rig`]): from example frames (displacements from the rest pose),
//! V = boundary displacements × frames (3B × F) and U = marker displacements × frames (3M × F).
//! - *seed* (the founding document's method): `A = U V⁺`, and for new markers `V' = A⁺ U'`;
//! - *ridge*: a direct map `V' = B U'`, `B = V Uᵀ (U Uᵀ + λ I)⁻¹`, λ chosen by k-fold
//!   cross-validation over the training frames.
//!
//! The interior then follows by MVC of the boundary displacements; vertices in no region keep
//! their rest position. Displacements (not absolute coordinates) are used throughout, so the
//! rest pose maps to the rest pose exactly.
//!
//! **Retargeting** ([`retarget`]): the fitted model shares the source topology, so a source
//! displacement dᵢ is carried over as `P'ᵢ = P'_rest + dᵢ` ([`ScaleMode::None`], the
//! document's way), or as `P'ᵢ = P'_rest + Jᵢ dᵢ` ([`ScaleMode::Jacobian`]), Jᵢ the Jacobian
//! of the registration's deformation at vertex i. The deformation is represented by a
//! thin-plate spline fitted from the rest source to the fitted rest positions on a farthest-point
//! sample of vertices ([`deformation_jacobians`]): it captures the registration's similarity
//! (scale *and* rotation) and its smooth non-rigid part, but not the vertex-level noise of a
//! dense refinement, which per-vertex deformation gradients would amplify.
//!
//! Or as `P'ᵢ = P'_rest + s R dᵢ` ([`ScaleMode::Prior`]), `s R` the rotation and scale of the
//! registration's prior fit ([`crate::basis`]): what is left of the source-to-scan map once the
//! prior's identity modes have explained the face's shape. In a linear face model (ICT, FLAME,
//! the Basel model) identity and expression are additive, so an expression's displacement does
//! not stretch with the face's proportions; the Jacobian does stretch it, by the proportions the
//! identity gives and by the fit's slide at the periphery. On the seven shared ICT cases with
//! an expression the Jacobian's error is 5.9–17.2 % of the true delta, the prior fit's
//! similarity's 0.3–1.6 %.
//!
//! **Data** (`data`, re-exported here): the region, marker, trajectory and morph-animation
//! types with their file-level checks; [`crate::io`] reads and writes them.

use std::time::Instant;

use glam::{DMat3, DVec3};
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

mod data;

pub use data::{Marker, MarkerTrajectories, MorphAnimation, RegionFile, RegionSpec, check_marker_list, check_markers, check_region_file};

use crate::mvc::{MvcRegion, MvcReport};
use crate::topology::Edges;
use crate::tps::Tps;
use crate::{Error, Mesh, Result};

// ---------------------------------------------------------------------------------------------
// Regions

/// A validated region: loop, interior, mean value coordinates.
#[derive(Debug, Clone)]
pub struct Region {
    /// Name.
    pub name: String,
    /// Coordinates (holds the loop and the interior).
    pub mvc: MvcRegion,
    /// True when the interior was derived from the loop (not listed in the file).
    pub derived_interior: bool,
}

/// Per-region summary, for reports.
#[derive(Debug, Clone, Serialize)]
pub struct RegionReport {
    /// Name.
    pub name: String,
    /// MVC statistics (loop length, interior count, negative weights).
    pub mvc: MvcReport,
    /// Interior derived from the loop.
    pub derived_interior: bool,
}

/// The regions of a face, validated against its rest mesh.
#[derive(Debug, Clone)]
pub struct RegionSet {
    /// The regions, in file order.
    pub regions: Vec<Region>,
    /// Every boundary vertex (union of the loops), sorted.
    pub boundary: Vec<u32>,
    /// Every vertex of some region (boundaries and interiors), sorted: "the face".
    pub face: Vec<u32>,
    /// Vertex count of the rest mesh.
    pub vertex_count: usize,
}

impl RegionSet {
    /// Validates `file` against `rest` and computes every region's mean value coordinates.
    /// `what` names the region file in errors.
    ///
    /// Checks: every vertex in range; each loop simple (no vertex twice) and closed along mesh
    /// edges (consecutive vertices, and the last and the first, share an edge); the loop
    /// separates the mesh (the triangles on its two sides are not connected without crossing
    /// it); the interior lies on one side (given interior vertices must all be enclosed; a
    /// derived interior is the side that does not reach the mesh border, else the left side of
    /// the loop: loops run counter-clockwise seen from outside); no vertex in two interiors, nor
    /// interior to one region and on the boundary of another.
    pub fn new(rest: &Mesh, file: &RegionFile, what: &str) -> Result<RegionSet> {
        check_region_file(file, what)?;
        let n = rest.positions.len();
        let topo = Topology::new(rest);
        let err = |m: String| Error::InvalidRegions { what: what.to_string(), message: m };
        let mut regions = Vec::with_capacity(file.regions.len());
        // Who owns each vertex: interior of region r (Some(r)), boundary of r.
        let mut interior_of: Vec<Option<usize>> = vec![None; n];
        let mut boundary_of: Vec<Option<usize>> = vec![None; n];
        for (ri, spec) in file.regions.iter().enumerate() {
            let interior = region_interior(&topo, spec, n).map_err(|m| err(format!("region {:?}: {m}", spec.name)))?;
            for &v in &interior {
                if let Some(o) = interior_of[v as usize] {
                    return Err(err(format!("vertex {v} is in the interiors of both {:?} and {:?}", file.regions[o].name, spec.name)));
                }
                interior_of[v as usize] = Some(ri);
            }
            for &v in &spec.boundary {
                boundary_of[v as usize].get_or_insert(ri);
            }
            regions.push((spec, interior));
        }
        for v in 0..n {
            if let (Some(i), Some(b)) = (interior_of[v], boundary_of[v]) {
                return Err(err(format!("vertex {v} is interior to {:?} and on the boundary of {:?}", file.regions[i].name, file.regions[b].name)));
            }
        }
        // Projected onto each region's best-fit plane (PCA). Projecting along the region's mean
        // vertex normal instead was tried on the bundled ICT set: no folds left in the nose, but a
        // slightly higher MVC floor (17.9 % vs 17.6 %).
        let built: Vec<Result<Region>> = regions
            .par_iter()
            .map(|(spec, interior)| {
                let mvc = MvcRegion::new(&rest.positions, &spec.boundary, interior, &format!("{what}: region {:?}", spec.name))?;
                Ok(Region { name: spec.name.clone(), mvc, derived_interior: spec.interior.is_none() })
            })
            .collect();
        let regions: Vec<Region> = built.into_iter().collect::<Result<_>>()?;
        let mut boundary: Vec<u32> = regions.iter().flat_map(|r| r.mvc.boundary.iter().copied()).collect();
        boundary.sort_unstable();
        boundary.dedup();
        let mut face: Vec<u32> = boundary.iter().copied().chain(regions.iter().flat_map(|r| r.mvc.interior.iter().copied())).collect();
        face.sort_unstable();
        face.dedup();
        Ok(RegionSet { regions, boundary, face, vertex_count: n })
    }

    /// Region summaries.
    pub fn report(&self) -> Vec<RegionReport> {
        self.regions.iter().map(|r| RegionReport { name: r.name.clone(), mvc: r.mvc.report.clone(), derived_interior: r.derived_interior }).collect()
    }

    /// The region set as a file with explicit interiors.
    pub fn to_file(&self, description: Option<String>) -> RegionFile {
        RegionFile {
            description,
            regions: self
                .regions
                .iter()
                .map(|r| RegionSpec { name: r.name.clone(), boundary: r.mvc.boundary.clone(), interior: Some(r.mvc.interior.clone()) })
                .collect(),
        }
    }

    /// Fills every interior vertex of `displacements` (one per mesh vertex) from the boundary
    /// displacements by MVC.
    pub fn fill_interiors(&self, displacements: &mut [DVec3]) {
        for r in &self.regions {
            r.mvc.apply(displacements);
        }
    }

    /// A full displacement field from boundary displacements (ordered as [`RegionSet::boundary`]):
    /// interiors by MVC, vertices in no region zero.
    pub fn displacements_from_boundary(&self, boundary: &[DVec3]) -> Vec<DVec3> {
        let mut d = vec![DVec3::ZERO; self.vertex_count];
        for (&v, &b) in self.boundary.iter().zip(boundary) {
            d[v as usize] = b;
        }
        self.fill_interiors(&mut d);
        d
    }
}

/// The rest mesh's adjacency for the region checks: its edges and the triangles they come from.
struct Topology<'a> {
    edges: Edges,
    triangles: &'a [[u32; 3]],
}

impl Topology<'_> {
    fn new(mesh: &Mesh) -> Topology<'_> {
        Topology { edges: Edges::new(mesh.positions.len(), &mesh.triangles), triangles: &mesh.triangles }
    }

    /// Whether `a` and `b` share a mesh edge.
    fn has_edge(&self, a: u32, b: u32) -> bool {
        self.edges.find(a, b).is_some()
    }

    /// The lowest triangle whose winding runs along `a → b`.
    fn half(&self, a: u32, b: u32) -> Option<u32> {
        self.edges.faces_along(self.triangles, a, b).next()
    }
}

/// The interior of one region (given or derived), after the loop checks. Errors are messages
/// (the caller adds the file and region names).
fn region_interior(topo: &Topology, spec: &RegionSpec, n: usize) -> std::result::Result<Vec<u32>, String> {
    let lp = &spec.boundary;
    if let Some(&v) = lp.iter().chain(spec.interior.iter().flatten()).find(|&&v| v as usize >= n) {
        return Err(format!("vertex {v} is out of range (the mesh has {n} vertices)"));
    }
    let on_loop = loop_vertices(lp, n)?;
    let loop_edges = loop_edges(topo, lp)?;
    let sides = LoopSides::flood(topo, lp, &loop_edges);
    if sides.left.iter().zip(&sides.right).any(|(&l, &r)| l && r) {
        return Err(
            "the boundary loop does not enclose its interior: the two sides of the loop are connected (does it cross itself or run into a mesh border?)".into(),
        );
    }
    let (lv, rv) = (sides.vertices(topo, &sides.left, &on_loop), sides.vertices(topo, &sides.right, &on_loop));
    match &spec.interior {
        Some(given) => given_interior(given, &on_loop, &lv, &rv),
        None => Ok(sides.enclosed(topo, &loop_edges, lv, rv)),
    }
}

/// The loop's vertices as flags over `0..n`; an error when one appears twice.
fn loop_vertices(lp: &[u32], n: usize) -> std::result::Result<Vec<bool>, String> {
    let mut on_loop = vec![false; n];
    for (i, &v) in lp.iter().enumerate() {
        if on_loop[v as usize] {
            return Err(format!("the boundary loop is not simple: vertex {v} appears twice (again at position {i})"));
        }
        on_loop[v as usize] = true;
    }
    Ok(on_loop)
}

/// The loop's edges `(lo, hi)`; an error when consecutive vertices share no mesh edge.
fn loop_edges(topo: &Topology, lp: &[u32]) -> std::result::Result<std::collections::HashSet<(u32, u32)>, String> {
    let m = lp.len();
    let mut loop_edges = std::collections::HashSet::with_capacity(m);
    for i in 0..m {
        let (a, b) = (lp[i], lp[(i + 1) % m]);
        if !topo.has_edge(a, b) {
            return Err(format!(
                "the boundary loop is not closed along mesh edges: vertices {a} and {b} (loop positions {i} and {}) share no edge",
                (i + 1) % m
            ));
        }
        loop_edges.insert((a.min(b), a.max(b)));
    }
    Ok(loop_edges)
}

/// The triangles left (half-edge a→b) and right (b→a) of the directed loop, each side
/// flood-filled from the loop without crossing loop edges.
struct LoopSides {
    left: Vec<bool>,
    right: Vec<bool>,
}

impl LoopSides {
    fn flood(topo: &Topology, lp: &[u32], loop_edges: &std::collections::HashSet<(u32, u32)>) -> LoopSides {
        let m = lp.len();
        let mut seeds_l = Vec::new();
        let mut seeds_r = Vec::new();
        for i in 0..m {
            let (a, b) = (lp[i], lp[(i + 1) % m]);
            if let Some(f) = topo.half(a, b) {
                seeds_l.push(f);
            }
            if let Some(f) = topo.half(b, a) {
                seeds_r.push(f);
            }
        }
        let flood = |seeds: &[u32]| -> Vec<bool> {
            let mut seen = vec![false; topo.triangles.len()];
            let mut stack: Vec<u32> = seeds.to_vec();
            for &s in seeds {
                seen[s as usize] = true;
            }
            while let Some(f) = stack.pop() {
                let t = topo.triangles[f as usize];
                for k in 0..3 {
                    let (a, b) = (t[k], t[(k + 1) % 3]);
                    if loop_edges.contains(&(a.min(b), a.max(b))) {
                        continue;
                    }
                    if let Some(g) = topo.half(b, a)
                        && !seen[g as usize]
                    {
                        seen[g as usize] = true;
                        stack.push(g);
                    }
                }
            }
            seen
        };
        LoopSides { left: flood(&seeds_l), right: flood(&seeds_r) }
    }

    /// The vertices of the triangles of `side` that are not on the loop, sorted.
    fn vertices(&self, topo: &Topology, side: &[bool], on_loop: &[bool]) -> Vec<u32> {
        let n = on_loop.len();
        let mut inside = vec![false; n];
        for (f, &s) in side.iter().enumerate() {
            if s {
                for &v in &topo.triangles[f] {
                    if !on_loop[v as usize] {
                        inside[v as usize] = true;
                    }
                }
            }
        }
        (0..n as u32).filter(|&v| inside[v as usize]).collect()
    }

    /// The enclosed side's vertices (`lv` left, `rv` right): the only side with triangles; else
    /// the side that does not reach the mesh border (apart from the loop's own edges); else the
    /// left side (loops run counter-clockwise seen from outside).
    fn enclosed(&self, topo: &Topology, loop_edges: &std::collections::HashSet<(u32, u32)>, lv: Vec<u32>, rv: Vec<u32>) -> Vec<u32> {
        let nl = self.left.iter().filter(|&&s| s).count();
        let nr = self.right.iter().filter(|&&s| s).count();
        let touches_border = |side: &[bool]| {
            side.iter().enumerate().any(|(f, &s)| {
                s && {
                    let t = topo.triangles[f];
                    (0..3).any(|k| {
                        let (a, b) = (t[k], t[(k + 1) % 3]);
                        topo.half(b, a).is_none() && !loop_edges.contains(&(a.min(b), a.max(b)))
                    })
                }
            })
        };
        if nl == 0 {
            rv
        } else if nr == 0 {
            lv
        } else {
            match (touches_border(&self.left), touches_border(&self.right)) {
                (true, false) => rv,
                _ => lv,
            }
        }
    }
}

/// A given interior, checked: off the loop, no vertex twice, all on one side of it (`lv` the
/// left side's vertices, `rv` the right's). Returned sorted.
fn given_interior(given: &[u32], on_loop: &[bool], lv: &[u32], rv: &[u32]) -> std::result::Result<Vec<u32>, String> {
    let mut seen = std::collections::HashSet::with_capacity(given.len());
    for &v in given {
        if on_loop[v as usize] {
            return Err(format!("vertex {v} is listed both on the boundary loop and in the interior"));
        }
        if !seen.insert(v) {
            return Err(format!("interior vertex {v} is listed twice"));
        }
    }
    let in_l: std::collections::HashSet<u32> = lv.iter().copied().collect();
    let in_r: std::collections::HashSet<u32> = rv.iter().copied().collect();
    if !given.iter().all(|v| in_l.contains(v)) && !given.iter().all(|v| in_r.contains(v)) {
        // Name a vertex that is on neither side, or on the minority side.
        let bad = given.iter().find(|v| !in_l.contains(v) && !in_r.contains(v)).or_else(|| given.iter().find(|v| !in_l.contains(v))).copied().unwrap_or(0);
        return Err(format!("interior vertex {bad} is not enclosed by the boundary loop (the listed interior lies on both sides of the loop, or off it)"));
    }
    let mut v = given.to_vec();
    v.sort_unstable();
    Ok(v)
}

// ---------------------------------------------------------------------------------------------
// Frames

/// Per-frame displacements of the morph targets' animation: frame f is `Σₖ w_fk δₖ`.
pub fn animation_displacements(deltas: &[Vec<DVec3>], animation: &MorphAnimation) -> Result<Vec<Vec<DVec3>>> {
    let n = deltas.first().map_or(0, Vec::len);
    if let Some((f, w)) = animation.weights.iter().enumerate().find(|(_, w)| w.len() != deltas.len()) {
        return Err(Error::input(&animation.name, format!("frame {f} has {} weights for {} morph targets", w.len(), deltas.len())));
    }
    Ok(animation
        .weights
        .par_iter()
        .map(|w| {
            let mut d = vec![DVec3::ZERO; n];
            for (k, &wk) in w.iter().enumerate() {
                if wk != 0.0 {
                    for (o, &x) in d.iter_mut().zip(&deltas[k]) {
                        *o += wk * x;
                    }
                }
            }
            d
        })
        .collect())
}

/// Checks that every frame (named by `names`) has `n` vertices and finite coordinates.
pub fn check_frames(frames: &[Vec<DVec3>], names: &[String], n: usize, rest_name: &str) -> Result<()> {
    for (i, f) in frames.iter().enumerate() {
        let name = names.get(i).cloned().unwrap_or_else(|| format!("frame {i}"));
        if f.len() != n {
            return Err(Error::input(
                name,
                format!("has {} vertices, but the rest mesh {rest_name} has {n}: frames must share the rest mesh's vertices", f.len()),
            ));
        }
        if let Some(v) = f.iter().position(|p| !p.is_finite()) {
            return Err(Error::input(name, format!("vertex {v} is not finite")));
        }
    }
    Ok(())
}

/// Displacements `frame − rest` of meshes sharing the rest mesh's vertices (checked; `names`
/// name the frames in errors).
pub fn displacements_from_meshes(rest: &Mesh, frames: &[Mesh], names: &[String], rest_name: &str) -> Result<Vec<Vec<DVec3>>> {
    let pos: Vec<Vec<DVec3>> = frames.iter().map(|m| m.positions.clone()).collect();
    check_frames(&pos, names, rest.positions.len(), rest_name)?;
    Ok(pos.into_iter().map(|p| p.iter().zip(&rest.positions).map(|(a, b)| *a - *b).collect()).collect())
}

// ---------------------------------------------------------------------------------------------
// Marker training

/// How to turn marker displacements into boundary displacements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The founding document's `A = U V⁺`, `V' = A⁺ U'`.
    Seed,
    /// Ridge-regularised direct map markers → boundary (λ by cross-validation). Default.
    #[default]
    Ridge,
}

/// How cross-validation deals the training frames into k folds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FoldLayout {
    /// Frame i in fold i mod k: for exchangeable examples (single-expression poses).
    #[default]
    Interleaved,
    /// k contiguous blocks in frame order (frame i of F in fold ⌊i k / F⌋): for the frames of a
    /// clip, whose neighbours are nearly equal and would otherwise sit on both sides of a split.
    Blocks,
}

impl FoldLayout {
    fn fold(self, i: usize, k: usize, f: usize) -> usize {
        match self {
            FoldLayout::Interleaved => i % k,
            FoldLayout::Blocks => i * k / f,
        }
    }
}

/// Training parameters.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainParams {
    /// Ridge λ candidates, relative to the mean squared marker displacement per coordinate
    /// (`tr(U Uᵀ) / 3M`). Default 10⁻⁶ … 10² by quarter decades.
    pub ridge_lambdas: Vec<f64>,
    /// Cross-validation folds over the training frames. Default 5.
    pub folds: usize,
    /// How frames are dealt into the folds. Default interleaved (example poses, in any order).
    pub fold_layout: FoldLayout,
    /// Singular values below `pinv_rtol × σ_max` are dropped in the seed method's
    /// pseudo-inverses. Default 1e-6.
    pub pinv_rtol: f64,
    /// Method written as the rig's default. Default ridge.
    pub default_method: Method,
}

impl Default for TrainParams {
    fn default() -> Self {
        TrainParams {
            ridge_lambdas: (-24..=8).map(|e| 10f64.powf(e as f64 / 4.0)).collect(),
            folds: 5,
            fold_layout: FoldLayout::Interleaved,
            pinv_rtol: 1e-6,
            default_method: Method::Ridge,
        }
    }
}

/// A dense matrix, row-major, for serialisation.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Matrix {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Row-major entries.
    pub data: Vec<f64>,
}

impl Matrix {
    fn from_na(m: &DMatrix<f64>) -> Matrix {
        let mut data = Vec::with_capacity(m.nrows() * m.ncols());
        for r in 0..m.nrows() {
            for c in 0..m.ncols() {
                data.push(m[(r, c)]);
            }
        }
        Matrix { rows: m.nrows(), cols: m.ncols(), data }
    }
    fn to_na(&self) -> Result<DMatrix<f64>> {
        if self.data.len() != self.rows * self.cols || self.data.iter().any(|x| !x.is_finite()) {
            return Err(Error::input("rig", format!("a {}×{} matrix with {} entries (or non-finite ones)", self.rows, self.cols, self.data.len())));
        }
        Ok(DMatrix::from_row_slice(self.rows, self.cols, &self.data))
    }
}

/// Held-out (or training) error of one method over the face vertices.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, Default, PartialEq)]
pub struct FaceError {
    /// Frames measured.
    pub frames: usize,
    /// Face vertices measured per frame.
    pub vertices: usize,
    /// Mean ‖reconstructed − true‖ over frames and face vertices (mesh units).
    pub mean_abs: f64,
    /// Mean ‖true displacement‖ over the same frames and vertices.
    pub mean_displacement_abs: f64,
    /// `mean_abs / mean_displacement_abs`.
    pub relative: f64,
    /// Largest vertex error.
    pub max_abs: f64,
}

/// Cross-validation of one ridge λ.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct CvPoint {
    /// λ relative to tr(U Uᵀ)/3M.
    pub lambda_rel: f64,
    /// λ used.
    pub lambda_abs: f64,
    /// Mean boundary vertex error over the held-out folds, relative to the mean boundary
    /// displacement.
    pub cv_relative: f64,
}

/// What training measured.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct TrainingReport {
    /// Training frames.
    pub train_frames: usize,
    /// Held-out frames.
    pub test_frames: usize,
    /// Markers.
    pub markers: usize,
    /// Boundary vertices (union of the loops).
    pub boundary_vertices: usize,
    /// Face vertices (region vertices).
    pub face_vertices: usize,
    /// Rank of the seed method's A (singular values kept).
    pub seed_rank: usize,
    /// Ridge cross-validation curve.
    pub cross_validation: Vec<CvPoint>,
    /// λ chosen (relative).
    pub ridge_lambda_rel: f64,
    /// Held-out error of the seed method (None without held-out frames).
    pub seed_test: Option<FaceError>,
    /// Held-out error of the ridge method.
    pub ridge_test: Option<FaceError>,
    /// Held-out error of MVC alone, from the *true* boundary: the floor both methods share.
    pub mvc_floor_test: Option<FaceError>,
    /// Training error of the seed method.
    pub seed_train: FaceError,
    /// Training error of the ridge method.
    pub ridge_train: FaceError,
    /// Seconds spent.
    pub seconds: f64,
}

/// A trained marker rig: everything `animate` needs besides the rest mesh.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Rig {
    /// fr-core version that trained it.
    pub version: String,
    /// The rest mesh (as given to training; the CLI stores an absolute path).
    pub rest_mesh: String,
    /// Rest mesh vertex count (checked when the rig is used).
    pub vertex_count: usize,
    /// Regions with explicit interiors.
    pub regions: RegionFile,
    /// Markers.
    pub markers: Vec<Marker>,
    /// Boundary vertices, sorted: the rows of the maps (3 per vertex, x y z).
    pub boundary: Vec<u32>,
    /// Seed method: A⁺ (3B × 3M), boundary displacements from marker displacements.
    pub seed_map: Matrix,
    /// Ridge method: B (3B × 3M).
    pub ridge_map: Matrix,
    /// Method used by default.
    pub default_method: Method,
    /// Training figures.
    pub training: TrainingReport,
}

fn stack(frames: &[Vec<DVec3>], verts: &[u32]) -> DMatrix<f64> {
    let mut m = DMatrix::<f64>::zeros(3 * verts.len(), frames.len());
    for (f, fr) in frames.iter().enumerate() {
        for (i, &v) in verts.iter().enumerate() {
            let d = fr[v as usize];
            m[(3 * i, f)] = d.x;
            m[(3 * i + 1, f)] = d.y;
            m[(3 * i + 2, f)] = d.z;
        }
    }
    m
}

fn pinv(m: &DMatrix<f64>, rtol: f64) -> Result<(DMatrix<f64>, usize)> {
    let svd = m.clone().svd(true, true);
    let smax = svd.singular_values.iter().cloned().fold(0.0, f64::max);
    let tol = rtol * smax;
    let rank = svd.singular_values.iter().filter(|&&s| s > tol).count();
    let p = svd.pseudo_inverse(tol).map_err(|e| Error::numerical("markers", format!("pseudo-inverse failed: {e}")))?;
    Ok((p, rank))
}

fn ridge_map(u: &DMatrix<f64>, v: &DMatrix<f64>, lambda: f64) -> Result<DMatrix<f64>> {
    ridge_solve(&(u * u.transpose()), &(u * v.transpose()), lambda)
}

/// B = V Uᵀ (U Uᵀ + λI)⁻¹  ⇔  (U Uᵀ + λI) Bᵀ = U Vᵀ, from `uut` = U Uᵀ and `uvt` = U Vᵀ.
fn ridge_solve(uut: &DMatrix<f64>, uvt: &DMatrix<f64>, lambda: f64) -> Result<DMatrix<f64>> {
    let mut g = uut.clone();
    for i in 0..g.nrows() {
        g[(i, i)] += lambda;
    }
    let sol = match g.clone().cholesky() {
        Some(c) => c.solve(uvt),
        None => g.lu().solve(uvt).ok_or_else(|| Error::numerical("markers", "the ridge system is singular"))?,
    };
    Ok(sol.transpose())
}

/// Mean boundary vertex error of predictions `p` vs truth `t` (both 3B × F).
fn boundary_error(p: &DMatrix<f64>, t: &DMatrix<f64>) -> (f64, f64) {
    let (mut e, mut d) = (0.0, 0.0);
    for f in 0..t.ncols() {
        for i in 0..t.nrows() / 3 {
            let dp = DVec3::new(p[(3 * i, f)] - t[(3 * i, f)], p[(3 * i + 1, f)] - t[(3 * i + 1, f)], p[(3 * i + 2, f)] - t[(3 * i + 2, f)]);
            e += dp.length();
            d += DVec3::new(t[(3 * i, f)], t[(3 * i + 1, f)], t[(3 * i + 2, f)]).length();
        }
    }
    (e, d)
}

/// Error over the face vertices of predicted vs true displacement fields.
pub fn face_error(face: &[u32], predicted: &[Vec<DVec3>], truth: &[Vec<DVec3>]) -> FaceError {
    let per: Vec<(f64, f64, f64)> = predicted
        .par_iter()
        .zip(truth)
        .map(|(p, t)| {
            let (mut e, mut d, mut mx) = (0.0, 0.0, 0.0f64);
            for &v in face {
                let x = p[v as usize].distance(t[v as usize]);
                e += x;
                mx = mx.max(x);
                d += t[v as usize].length();
            }
            (e, d, mx)
        })
        .collect();
    let (e, d, mx) = per.iter().fold((0.0, 0.0, 0.0f64), |a, b| (a.0 + b.0, a.1 + b.1, a.2.max(b.2)));
    let cnt = (face.len() * truth.len()).max(1) as f64;
    FaceError {
        frames: truth.len(),
        vertices: face.len(),
        mean_abs: e / cnt,
        mean_displacement_abs: d / cnt,
        relative: if d > 0.0 { e / d } else { 0.0 },
        max_abs: mx,
    }
}

/// The ridge λ chosen by k-fold cross-validation over `params.ridge_lambdas` (relative to the
/// mean squared marker displacement): every candidate's held-out boundary error, and the best.
fn ridge_cross_validation(u: &DMatrix<f64>, v: &DMatrix<f64>, params: &TrainParams) -> Result<(Vec<CvPoint>, CvPoint)> {
    let f = u.ncols();
    let k = params.folds.min(f);
    let scale = (u * u.transpose()).trace() / u.nrows() as f64;
    // Per fold: the training part's U Uᵀ and U Vᵀ once, then every λ.
    let mut sums = vec![(0.0, 0.0); params.ridge_lambdas.len()];
    for fold in 0..k {
        let tr: Vec<usize> = (0..f).filter(|&i| params.fold_layout.fold(i, k, f) != fold).collect();
        let te: Vec<usize> = (0..f).filter(|&i| params.fold_layout.fold(i, k, f) == fold).collect();
        let (utr, ute, vte) = (u.select_columns(&tr), u.select_columns(&te), v.select_columns(&te));
        let (g, rhs) = (&utr * utr.transpose(), &utr * v.select_columns(&tr).transpose());
        for (li, &rel) in params.ridge_lambdas.iter().enumerate() {
            let b = ridge_solve(&g, &rhs, rel * scale)?;
            let (ee, dd) = boundary_error(&(&b * &ute), &vte);
            sums[li].0 += ee;
            sums[li].1 += dd;
        }
    }
    let cv: Vec<CvPoint> = params
        .ridge_lambdas
        .iter()
        .zip(&sums)
        .map(|(&rel, &(e, d))| CvPoint { lambda_rel: rel, lambda_abs: rel * scale, cv_relative: if d > 0.0 { e / d } else { 0.0 } })
        .collect();
    let best = cv.iter().min_by(|a, b| a.cv_relative.total_cmp(&b.cv_relative)).copied().ok_or_else(|| Error::numerical("markers", "no λ candidate"))?;
    Ok((cv, best))
}

/// Trains a marker rig on example frames.
///
/// `train_frames` and `test_frames` are displacement fields (frame − rest, one entry per rest
/// vertex); the test frames are only measured (held-out error of both methods, and the MVC
/// floor: the error of MVC from the *true* boundary). `rest_name` is stored in the rig.
pub fn train(
    rest: &Mesh,
    rest_name: &str,
    regions: &RegionSet,
    markers: &[Marker],
    train_frames: &[Vec<DVec3>],
    test_frames: &[Vec<DVec3>],
    params: &TrainParams,
) -> Result<Rig> {
    let t0 = Instant::now();
    let n = rest.positions.len();
    if regions.vertex_count != n {
        return Err(Error::input("regions", format!("built for {} vertices, the rest mesh has {n}", regions.vertex_count)));
    }
    check_markers(markers, rest, "markers")?;
    if markers.is_empty() {
        return Err(Error::input("markers", "no markers"));
    }
    if train_frames.len() < 2 {
        return Err(Error::input("frames", format!("training needs at least 2 example frames, got {}", train_frames.len())));
    }
    let names: Vec<String> = (0..train_frames.len()).map(|i| format!("training frame {i}")).collect();
    check_frames(train_frames, &names, n, rest_name)?;
    let names: Vec<String> = (0..test_frames.len()).map(|i| format!("held-out frame {i}")).collect();
    check_frames(test_frames, &names, n, rest_name)?;
    if params.folds < 2 || params.ridge_lambdas.is_empty() || params.ridge_lambdas.iter().any(|l| !(*l >= 0.0) || !l.is_finite()) {
        return Err(Error::input("train params", "folds must be ≥ 2 and ridge_lambdas a non-empty list of finite values ≥ 0"));
    }
    let mverts: Vec<u32> = markers.iter().map(|m| m.vertex).collect();
    let u = stack(train_frames, &mverts);
    let v = stack(train_frames, &regions.boundary);

    // Seed: A = U V⁺ ; V' = A⁺ U'.
    let (vp, _) = pinv(&v, params.pinv_rtol)?;
    let a = &u * vp;
    let (seed, seed_rank) = pinv(&a, params.pinv_rtol)?;

    // Ridge with λ by k-fold CV.
    let f = train_frames.len();
    let (cv, best) = ridge_cross_validation(&u, &v, params)?;
    let ridge = ridge_map(&u, &v, best.lambda_abs)?;

    let mut rig = Rig {
        version: crate::VERSION.to_string(),
        rest_mesh: rest_name.to_string(),
        vertex_count: n,
        regions: regions.to_file(None),
        markers: markers.to_vec(),
        boundary: regions.boundary.clone(),
        seed_map: Matrix::from_na(&seed),
        ridge_map: Matrix::from_na(&ridge),
        default_method: params.default_method,
        training: TrainingReport::default(),
    };
    let anim = Animator::new(&rig, rest, regions.clone())?;
    let measure = |method: Method, frames: &[Vec<DVec3>]| -> FaceError {
        let md: Vec<Vec<DVec3>> = frames.iter().map(|fr| mverts.iter().map(|&m| fr[m as usize]).collect()).collect();
        let p = anim.displacements(&md, method);
        face_error(&regions.face, &p, frames)
    };
    let floor = |frames: &[Vec<DVec3>]| -> FaceError {
        let p: Vec<Vec<DVec3>> =
            frames.par_iter().map(|fr| regions.displacements_from_boundary(&regions.boundary.iter().map(|&b| fr[b as usize]).collect::<Vec<_>>())).collect();
        face_error(&regions.face, &p, frames)
    };
    let has_test = !test_frames.is_empty();
    rig.training = TrainingReport {
        train_frames: f,
        test_frames: test_frames.len(),
        markers: markers.len(),
        boundary_vertices: regions.boundary.len(),
        face_vertices: regions.face.len(),
        seed_rank,
        cross_validation: cv,
        ridge_lambda_rel: best.lambda_rel,
        seed_test: has_test.then(|| measure(Method::Seed, test_frames)),
        ridge_test: has_test.then(|| measure(Method::Ridge, test_frames)),
        mvc_floor_test: has_test.then(|| floor(test_frames)),
        seed_train: measure(Method::Seed, train_frames),
        ridge_train: measure(Method::Ridge, train_frames),
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok(rig)
}

/// A rig ready to animate: the maps as matrices and the regions' MVC.
#[derive(Debug, Clone)]
pub struct Animator {
    /// The regions (MVC).
    pub regions: RegionSet,
    /// Marker vertices.
    pub marker_vertices: Vec<u32>,
    /// Marker names.
    pub marker_names: Vec<String>,
    /// Rest positions of the markers.
    pub marker_rest: Vec<DVec3>,
    seed: DMatrix<f64>,
    ridge: DMatrix<f64>,
    /// Default method of the rig.
    pub default_method: Method,
}

impl Animator {
    /// Checks the rig against the rest mesh and prepares it. `regions` must be built from
    /// `rig.regions` on `rest` (see [`Animator::from_rig`]).
    pub fn new(rig: &Rig, rest: &Mesh, regions: RegionSet) -> Result<Animator> {
        let n = rest.positions.len();
        if rig.vertex_count != n {
            return Err(Error::input("rig", format!("trained on a rest mesh of {} vertices, this one has {n}", rig.vertex_count)));
        }
        check_markers(&rig.markers, rest, "rig")?;
        if regions.boundary != rig.boundary {
            return Err(Error::input("rig", "its boundary vertex list does not match its regions"));
        }
        let (b3, m3) = (3 * rig.boundary.len(), 3 * rig.markers.len());
        let seed = rig.seed_map.to_na()?;
        let ridge = rig.ridge_map.to_na()?;
        for (name, m) in [("seed_map", &seed), ("ridge_map", &ridge)] {
            if m.nrows() != b3 || m.ncols() != m3 {
                return Err(Error::input("rig", format!("{name} is {}×{}, expected {b3}×{m3}", m.nrows(), m.ncols())));
            }
        }
        Ok(Animator {
            marker_vertices: rig.markers.iter().map(|m| m.vertex).collect(),
            marker_names: rig.markers.iter().map(|m| m.name.clone()).collect(),
            marker_rest: rig.markers.iter().map(|m| rest.positions[m.vertex as usize]).collect(),
            regions,
            seed,
            ridge,
            default_method: rig.default_method,
        })
    }

    /// Builds the regions from the rig and prepares it.
    pub fn from_rig(rig: &Rig, rest: &Mesh, what: &str) -> Result<Animator> {
        let regions = RegionSet::new(rest, &rig.regions, what)?;
        Animator::new(rig, rest, regions).map_err(|e| e.about("rig", what))
    }

    /// Full displacement fields, one per frame, from marker displacements
    /// (`marker_displacements[frame][marker]`, markers in the rig's order).
    pub fn displacements(&self, marker_displacements: &[Vec<DVec3>], method: Method) -> Vec<Vec<DVec3>> {
        let map = match method {
            Method::Seed => &self.seed,
            Method::Ridge => &self.ridge,
        };
        marker_displacements
            .par_iter()
            .map(|md| {
                let mut u = nalgebra::DVector::<f64>::zeros(3 * md.len());
                for (i, d) in md.iter().enumerate() {
                    u[3 * i] = d.x;
                    u[3 * i + 1] = d.y;
                    u[3 * i + 2] = d.z;
                }
                let b = map * u;
                let bd: Vec<DVec3> = (0..b.len() / 3).map(|i| DVec3::new(b[3 * i], b[3 * i + 1], b[3 * i + 2])).collect();
                self.regions.displacements_from_boundary(&bd)
            })
            .collect()
    }

    /// Marker displacements from absolute trajectories whose markers are named `names`
    /// (any order; every rig marker must be there, extra markers are an error).
    pub fn marker_displacements(&self, names: &[String], positions: &[Vec<DVec3>], what: &str) -> Result<Vec<Vec<DVec3>>> {
        let mut col = Vec::with_capacity(self.marker_names.len());
        for m in &self.marker_names {
            let c = names.iter().position(|n| n == m).ok_or_else(|| Error::input(what, format!("marker {m:?} of the rig has no trajectory")))?;
            col.push(c);
        }
        if let Some(extra) = names.iter().find(|n| !self.marker_names.contains(n)) {
            return Err(Error::input(what, format!("marker {extra:?} is not in the rig (its markers: {})", self.marker_names.join(", "))));
        }
        Ok(positions.iter().map(|row| col.iter().zip(&self.marker_rest).map(|(&c, &r)| row[c] - r).collect()).collect())
    }
}

// ---------------------------------------------------------------------------------------------
// Retargeting

/// How source displacements are carried onto the fitted model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleMode {
    /// `P'ᵢ = P'_rest + dᵢ` (the founding document).
    None,
    /// `P'ᵢ = P'_rest + Jᵢ dᵢ`, Jᵢ the registration's deformation Jacobian at vertex i. Default.
    #[default]
    Jacobian,
    /// `P'ᵢ = P'_rest + s R dᵢ`, `s R` the registration's prior-fit similarity
    /// ([`RetargetParams::prior_pose`]; module docs).
    Prior,
}

/// Retargeting parameters.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetargetParams {
    /// Displacement mapping. Default jacobian.
    pub scale: ScaleMode,
    /// Vertices (farthest-point sample) carrying the deformation TPS. Default 100.
    pub samples: usize,
    /// λ of the deformation TPS, relative to the source's bounding-box diagonal. Default 1.0: a
    /// strongly smoothed warp, so J follows the registration's rotation, overall scale and
    /// large-scale proportions but not local shape detail (identity features, the scan's own
    /// expression, refinement noise), which expression deltas do not scale with. On the bundled
    /// remeshed case with two expressions: 7.3 % error at λ = 1, 8.6 % at 0.1, 13 % at 1e-3
    /// (400 samples) — see tests/animation.rs.
    pub regularization: f64,
    /// [`ScaleMode::Prior`]: the registration's prior fit, source → target (its translation is
    /// not used: displacements are vectors). Set by the caller from the registration (the
    /// report's `basis_fit.target_from_source`), never read from a configuration file.
    #[serde(skip)]
    pub prior_pose: Option<crate::rigid::Similarity>,
}

impl Default for RetargetParams {
    fn default() -> Self {
        RetargetParams { scale: ScaleMode::Jacobian, samples: 100, regularization: 1.0, prior_pose: None }
    }
}

/// What retargeting measured.
#[derive(Debug, Clone, Serialize, Default)]
pub struct RetargetReport {
    /// Scale mode used.
    pub scale: ScaleMode,
    /// Displacement fields mapped.
    pub fields: usize,
    /// Vertices.
    pub vertices: usize,
    /// TPS samples (0 without Jacobian scaling).
    pub samples: usize,
    /// Mean of the Jacobians' cube-root determinant (the local scale factor), min and max
    /// (with the prior scaling: its scale s at every vertex).
    pub jacobian_scale_mean: f64,
    /// Smallest local scale.
    pub jacobian_scale_min: f64,
    /// Largest local scale.
    pub jacobian_scale_max: f64,
    /// Deformation TPS residual at its samples, mean (mesh units of the fitted model).
    pub tps_residual_mean: f64,
    /// Seconds.
    pub seconds: f64,
}

/// Jacobians of the registration's deformation rest source → fitted at every vertex: a TPS fitted
/// on a farthest-point sample (`params.samples` vertices, λ = `params.regularization` × source
/// diagonal). Returns the Jacobians and the TPS's mean residual at its samples.
pub fn deformation_jacobians(src: &[DVec3], fitted: &[DVec3], params: &RetargetParams) -> Result<(Vec<DMat3>, f64, usize)> {
    if src.len() != fitted.len() {
        return Err(Error::input("retarget", format!("the source has {} vertices, the fitted model {}", src.len(), fitted.len())));
    }
    let idx: Vec<usize> = crate::spatial::farthest_point_sample(src, params.samples.max(4)).into_iter().map(|i| i as usize).collect();
    let s: Vec<DVec3> = idx.iter().map(|&i| src[i]).collect();
    let d: Vec<DVec3> = idx.iter().map(|&i| fitted[i]).collect();
    let diag = crate::Aabb::from_points(src).diagonal();
    let tps = Tps::fit(&s, &d, params.regularization.max(0.0) * diag)?;
    let res = s.iter().zip(&d).map(|(a, b)| tps.apply(*a).distance(*b)).sum::<f64>() / s.len().max(1) as f64;
    Ok((tps.jacobians(src), res, idx.len()))
}

/// The prior fit's similarity (source → target) in a parsed `fr register` report
/// (`registration.basis_fit.target_from_source`; in an `fr expressions` report, its
/// `neutral_registration`'s), for [`ScaleMode::Prior`]. `Ok(None)`: a registration's report
/// without a prior fit (`--no-prior`, `--mode seed`). Its `registration.source_vertices` must be
/// `source_vertices`. `origin` names the report in errors ([`crate::io::read_prior_pose`] reads
/// the file).
pub fn prior_pose_of_report(v: &serde_json::Value, source_vertices: usize, origin: &std::path::Path) -> Result<Option<crate::rigid::Similarity>> {
    use serde_json::Value;
    // An `fr expressions` report holds its neutral's registration report.
    let v = v.get("neutral_registration").filter(|r| r.is_object()).unwrap_or(v);
    let at = |what: &str, msg: String| Error::parse(origin, Some(what.to_string()), msg);
    let reg = v.get("registration").ok_or_else(|| at("registration", "no `registration` section: not a `fr register` report".into()))?;
    let n = reg.get("source_vertices").and_then(Value::as_u64).ok_or_else(|| at("registration.source_vertices", "missing or not a count".into()))?;
    if n != source_vertices as u64 {
        return Err(at("registration.source_vertices", format!("the report is of a source with {n} vertices, this source has {source_vertices}")));
    }
    let fit = match reg.get("basis_fit") {
        None | Some(Value::Null) => return Ok(None),
        Some(f) => f,
    };
    let t = fit.get("target_from_source").ok_or_else(|| at("registration.basis_fit", "no `target_from_source`".into()))?;
    let field = "registration.basis_fit.target_from_source";
    let scale = t.get("scale").and_then(Value::as_f64).ok_or_else(|| at(&format!("{field}.scale"), "missing or not a number".into()))?;
    let rows: [[f64; 3]; 3] = t
        .get("rotation")
        .cloned()
        .ok_or_else(|| at(&format!("{field}.rotation"), "missing".into()))
        .and_then(|r| serde_json::from_value(r).map_err(|e| at(&format!("{field}.rotation"), format!("expected a 3×3 array of rows: {e}"))))?;
    let translation: [f64; 3] = t.get("translation").cloned().and_then(|x| serde_json::from_value(x).ok()).unwrap_or([0.0; 3]);
    // Rows as columns, transposed: the row-major matrix `Similarity`'s serializer writes.
    let rotation = DMat3::from_cols_array_2d(&rows).transpose();
    Ok(Some(crate::rigid::Similarity { rotation, translation: DVec3::from_array(translation), scale }))
}

/// A prior fit's similarity as retargeting uses it: a proper rotation and a finite positive scale.
fn check_pose(pose: &crate::rigid::Similarity) -> Result<()> {
    let r = pose.rotation;
    let off = (r.transpose() * r - DMat3::IDENTITY).to_cols_array().iter().fold(0.0f64, |a, x| a.max(x.abs()));
    if !(pose.scale.is_finite() && pose.scale > 0.0) {
        return Err(Error::input("retarget", format!("the prior fit's scale {} is not a finite positive number", pose.scale)));
    }
    if !(off <= 1e-6 && r.determinant() > 0.0) {
        return Err(Error::input("retarget", "the prior fit's rotation is not a proper rotation (orthonormal, determinant +1)"));
    }
    Ok(())
}

/// Retargets displacement fields of the source onto the fitted model (same topology): returns
/// the fitted model's displacement fields (add them to the fitted rest positions).
pub fn retarget(src: &Mesh, fitted: &Mesh, fields: &[Vec<DVec3>], params: &RetargetParams) -> Result<(Vec<Vec<DVec3>>, RetargetReport)> {
    let t0 = Instant::now();
    let n = src.positions.len();
    if fitted.positions.len() != n {
        return Err(Error::input(
            "retarget",
            format!("the fitted model has {} vertices, the source {n}: it must be the source registered (same topology)", fitted.positions.len()),
        ));
    }
    if fitted.triangles != src.triangles {
        return Err(Error::input("retarget", "the fitted model's triangles differ from the source's: it must be the source registered (same topology)"));
    }
    let names: Vec<String> = (0..fields.len()).map(|i| format!("animation field {i}")).collect();
    check_frames(fields, &names, n, "the source")?;
    let mut report = RetargetReport { scale: params.scale, fields: fields.len(), vertices: n, ..Default::default() };
    let out = match params.scale {
        ScaleMode::None => fields.to_vec(),
        ScaleMode::Jacobian => {
            let (j, res, k) = deformation_jacobians(&src.positions, &fitted.positions, params)?;
            let scales: Vec<f64> = j.iter().map(|m| m.determinant().abs().cbrt()).collect();
            report.samples = k;
            report.tps_residual_mean = res;
            report.jacobian_scale_mean = scales.iter().sum::<f64>() / n.max(1) as f64;
            report.jacobian_scale_min = scales.iter().cloned().fold(f64::INFINITY, f64::min);
            report.jacobian_scale_max = scales.iter().cloned().fold(0.0, f64::max);
            fields.par_iter().map(|f| f.iter().zip(&j).map(|(d, m)| *m * *d).collect()).collect()
        }
        ScaleMode::Prior => {
            let pose = params
                .prior_pose
                .ok_or_else(|| Error::input("retarget", "the prior scaling needs the registration's prior fit (its similarity), and none was given"))?;
            check_pose(&pose)?;
            let m = pose.rotation * pose.scale;
            (report.jacobian_scale_mean, report.jacobian_scale_min, report.jacobian_scale_max) = (pose.scale, pose.scale, pose.scale);
            fields.par_iter().map(|f| f.iter().map(|d| m * *d).collect()).collect()
        }
    };
    report.seconds = t0.elapsed().as_secs_f64();
    Ok((out, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flat grid mesh (nx × ny vertices), CCW seen from +z.
    fn grid(nx: usize, ny: usize) -> Mesh {
        let mut p = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                p.push(DVec3::new(i as f64, j as f64, 0.0));
            }
        }
        let mut t = Vec::new();
        let id = |i: usize, j: usize| (j * nx + i) as u32;
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        Mesh::new(p, t)
    }

    /// The square loop (i0..=i1) × (j0..=j1) of a grid, CCW.
    fn square(nx: usize, i0: usize, i1: usize, j0: usize, j1: usize) -> Vec<u32> {
        let id = |i: usize, j: usize| (j * nx + i) as u32;
        let mut l = Vec::new();
        for i in i0..i1 {
            l.push(id(i, j0));
        }
        for j in j0..j1 {
            l.push(id(i1, j));
        }
        for i in (i0 + 1..=i1).rev() {
            l.push(id(i, j1));
        }
        for j in (j0 + 1..=j1).rev() {
            l.push(id(i0, j));
        }
        l
    }

    #[test]
    fn derived_interiors_and_linear_precision_on_a_grid() {
        let m = grid(12, 12);
        let file = RegionFile {
            description: None,
            regions: vec![
                RegionSpec { name: "a".into(), boundary: square(12, 1, 5, 1, 6), interior: None },
                RegionSpec { name: "b".into(), boundary: square(12, 5, 10, 2, 9), interior: None },
            ],
        };
        let rs = RegionSet::new(&m, &file, "grid").unwrap();
        assert_eq!(rs.regions[0].mvc.interior.len(), 3 * 4);
        assert_eq!(rs.regions[1].mvc.interior.len(), 4 * 6);
        // Reversed loop: same interior (the side away from the mesh border).
        let mut rev = file.clone();
        rev.regions[0].boundary.reverse();
        assert_eq!(RegionSet::new(&m, &rev, "grid").unwrap().regions[0].mvc.interior, rs.regions[0].mvc.interior);
        // Affine displacement of the boundary → same affine field inside.
        let f = |p: DVec3| DVec3::new(0.1 * p.x + 0.2 * p.y, -0.3 * p.x + 1.0, 0.05 * p.y);
        let bd: Vec<DVec3> = rs.boundary.iter().map(|&v| f(m.positions[v as usize])).collect();
        let d = rs.displacements_from_boundary(&bd);
        for r in &rs.regions {
            assert_eq!(r.mvc.report.negative_weight_vertices, 0);
            for &v in &r.mvc.interior {
                assert!(d[v as usize].distance(f(m.positions[v as usize])) < 1e-9);
            }
        }
        // Rest pose exactly.
        let z = rs.displacements_from_boundary(&vec![DVec3::ZERO; rs.boundary.len()]);
        assert!(z.iter().all(|v| *v == DVec3::ZERO));
    }

    #[test]
    fn fold_layouts() {
        let (k, f) = (5, 53);
        let blocks: Vec<usize> = (0..f).map(|i| FoldLayout::Blocks.fold(i, k, f)).collect();
        assert!(blocks.windows(2).all(|w| w[0] <= w[1]) && blocks[0] == 0 && blocks[f - 1] == k - 1);
        for q in 0..k {
            let n = blocks.iter().filter(|&&b| b == q).count();
            assert!((10..=11).contains(&n), "fold {q}: {n} frames");
        }
        assert_eq!((0..7).map(|i| FoldLayout::Interleaved.fold(i, k, f)).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4, 0, 1]);
    }

    #[test]
    fn region_errors_are_clear() {
        let m = grid(12, 12);
        let mk = |boundary: Vec<u32>, interior: Option<Vec<u32>>| RegionFile {
            description: None,
            regions: vec![RegionSpec { name: "r".into(), boundary, interior }],
        };
        let msg = |f: RegionFile| RegionSet::new(&m, &f, "r.json").unwrap_err().to_string();
        let mut open = square(12, 1, 5, 1, 6);
        open.remove(3);
        assert!(msg(mk(open, None)).contains("not closed"));
        let mut dup = square(12, 1, 5, 1, 6);
        dup[4] = dup[2];
        assert!(msg(mk(dup, None)).contains("not simple"));
        let e = msg(mk(square(12, 1, 5, 1, 6), Some(vec![12 * 3 + 3, 12 * 8 + 8])));
        assert!(e.contains("not enclosed"), "{e}");
        assert!(msg(mk(square(12, 1, 5, 1, 6), Some(vec![500]))).contains("out of range"));
        let two = RegionFile {
            description: None,
            regions: vec![
                RegionSpec { name: "a".into(), boundary: square(12, 1, 6, 1, 6), interior: None },
                RegionSpec { name: "b".into(), boundary: square(12, 2, 5, 2, 5), interior: None },
            ],
        };
        let e = RegionSet::new(&m, &two, "r.json").unwrap_err().to_string();
        assert!(e.contains("interior"), "{e}");
    }

    #[test]
    fn training_recovers_a_linear_rig_and_retargeting_scales() {
        let m = grid(12, 12);
        let file = RegionFile { description: None, regions: vec![RegionSpec { name: "a".into(), boundary: square(12, 1, 10, 1, 10), interior: None }] };
        let rs = RegionSet::new(&m, &file, "grid").unwrap();
        // Frames: affine fields (reproduced exactly by MVC), 6 basis modes.
        let modes: Vec<Box<dyn Fn(DVec3) -> DVec3>> = vec![
            Box::new(|p| DVec3::new(p.x, 0.0, 0.0)),
            Box::new(|p| DVec3::new(0.0, p.y, 0.0)),
            Box::new(|p| DVec3::new(0.0, 0.0, p.x + p.y)),
            Box::new(|_| DVec3::X),
            Box::new(|p| DVec3::new(p.y, 0.0, 0.0)),
            Box::new(|_| DVec3::Z),
        ];
        let frame = |w: &[f64]| -> Vec<DVec3> { m.positions.iter().map(|&p| (0..6).fold(DVec3::ZERO, |a, k| a + w[k] * modes[k](p))).collect() };
        let train_f: Vec<Vec<DVec3>> = (0..6).map(|k| frame(&(0..6).map(|j| if j == k { 0.1 } else { 0.0 }).collect::<Vec<_>>())).collect();
        let test_f: Vec<Vec<DVec3>> = (0..4).map(|s| frame(&(0..6).map(|j| 0.01 * ((j * 7 + s * 3) % 5) as f64).collect::<Vec<_>>())).collect();
        let markers: Vec<Marker> = [13u32, 22, 100, 125, 70].iter().enumerate().map(|(i, &v)| Marker { name: format!("m{i}"), vertex: v }).collect();
        let rig = train(&m, "grid", &rs, &markers, &train_f, &test_f, &TrainParams::default()).unwrap();
        let t = &rig.training;
        assert!(t.mvc_floor_test.unwrap().relative < 1e-9, "{:?} {:?}", rs.report(), t.mvc_floor_test);
        assert!(t.seed_test.unwrap().relative < 1e-2, "{t:?}");
        assert!(t.ridge_test.unwrap().relative < 1e-2, "{t:?}");
        // Retargeting onto a scaled, rotated copy: the Jacobian maps displacements exactly.
        let r = DMat3::from_rotation_z(0.7) * 1.7;
        let bumpy = m.with_positions(m.positions.iter().map(|&p| p + DVec3::Z * (0.05 * (p.x - 5.0) * (p.y - 4.0))).collect());
        let fitted = m.with_positions(bumpy.positions.iter().map(|&p| r * p + DVec3::ONE).collect());
        let (out, rep) = retarget(&bumpy, &fitted, &train_f, &RetargetParams { regularization: 0.0, samples: 40, ..Default::default() }).unwrap();
        assert!((rep.jacobian_scale_mean - 1.7).abs() < 1e-6, "{rep:?}");
        for (o, f) in out.iter().zip(&train_f) {
            assert!(o.iter().zip(f).all(|(a, b)| a.distance(r * *b) < 1e-6));
        }
    }

    #[test]
    fn the_prior_scaling_maps_by_the_prior_fits_similarity_and_ignores_the_fits_stretch() {
        let m = grid(6, 6);
        // A fitted copy stretched ×2 along x (proportions the Jacobian would carry) and turned.
        let turn = DMat3::from_rotation_y(0.4);
        let fitted = m.with_positions(m.positions.iter().map(|&p| turn * DVec3::new(2.0 * p.x, p.y, p.z)).collect());
        let fields = vec![m.positions.iter().map(|&p| DVec3::new(0.1, -0.2, 0.3) + 0.01 * p).collect::<Vec<_>>()];
        let pose = crate::rigid::Similarity { rotation: turn, translation: DVec3::new(5.0, 6.0, 7.0), scale: 1.5 };
        let params = RetargetParams { scale: ScaleMode::Prior, prior_pose: Some(pose), ..Default::default() };
        let (out, rep) = retarget(&m, &fitted, &fields, &params).unwrap();
        assert_eq!(rep.scale, ScaleMode::Prior);
        assert_eq!(rep.jacobian_scale_mean, 1.5);
        for (o, d) in out[0].iter().zip(&fields[0]) {
            assert!(o.distance(1.5 * (turn * *d)) < 1e-12, "{o} vs {}", 1.5 * (turn * *d));
        }
        // Without a pose, or with one that is not a similarity: an error, not a guess.
        let none = RetargetParams { scale: ScaleMode::Prior, ..Default::default() };
        assert!(retarget(&m, &fitted, &fields, &none).unwrap_err().to_string().contains("prior fit"));
        for bad in [
            crate::rigid::Similarity { scale: f64::NAN, ..pose },
            crate::rigid::Similarity { scale: -1.0, ..pose },
            crate::rigid::Similarity { rotation: turn * 1.1, ..pose },
            crate::rigid::Similarity { rotation: -turn, ..pose },
        ] {
            let p = RetargetParams { prior_pose: Some(bad), ..params.clone() };
            assert!(retarget(&m, &fitted, &fields, &p).is_err(), "{bad:?} accepted");
        }
    }
}

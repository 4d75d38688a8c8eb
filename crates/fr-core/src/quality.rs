//! How good a fit is, per source vertex and in one headline, from what the fit itself knows
//! (no ground truth).
//!
//! **Coverage.** A scan vouches for the surface only near its samples. Let ℓ be the scan's
//! sample spacing where the face lies on it: the median edge length of the scan triangles
//! whose corners all lie within the projection gate of the fitted surface (all the scan's
//! triangles when none does). A fitted vertex `xᵢ` is *covered* when both hold:
//! - *fit → scan*: a scan vertex lies within `K·ℓ` of `xᵢ` ([`COVERAGE_REACH`] `K`);
//! - *scan → fit*: a scan vertex within `K·ℓ` of the fitted surface maps, through its closest
//!   point on the fitted mesh (barycentric on the fitted triangle), to a point of the source's
//!   rest frame within `K·ℓ / s` of vertex `i` (`s` the median stretch of the source's edges
//!   from rest to fitted). A fit that squeezed a part of the face without data onto the edge
//!   of a hole or a crop puts those vertices near scan samples, but the samples then map to
//!   few of them: the rest of the squeezed part stays uncovered.
//!
//! **Provenance.**
//! - `filled`: not covered (a hole, a crop, outside the scan), or covered only where the fill
//!   put it (below): the position comes from the TPS and the prior;
//! - `fitted`: covered, and its pair in the refinement's projection gates
//!   ([`crate::correspondence::pair`] at the final position, the gate
//!   `projection_max_distance` × D, normals within `max_normal_angle`, not on a triangle that
//!   touches the scan's border when `reject_border`) is accepted;
//! - `rejected`: covered, but the pair is refused: no scan point within the gate (an outlier
//!   the fit did not pin), a normal that disagrees, or the scan's border.
//!
//! A refused vertex's position is the fill's, not the data's, and so is, near the edge of the
//! fitted region, the position of a vertex whose pair was accepted: where a fit slid a part of
//! the face without data onto the scan's edge, that position lies on the scan although the
//! vertex does not, and the fitted vertices beside it slid with it (the slide is along the
//! surface and keeps its lengths, so neither the pair nor the squeeze tells). So every covered
//! vertex is checked again (fit → scan) at the position that the data farther in predicts: the
//! similarity (Umeyama) that maps the rest positions of its [`NEIGHBOURHOOD`] nearest *anchored*
//! vertices (rest frame) onto their fitted positions, applied to its own rest position `pᵢ`.
//! It is `filled` when `pᵢ` lies beyond `K·ℓ` of every scan vertex and the nearest one is on
//! the scan's border: `pᵢ` is then off the scan's edge (over a crop or a hole). A `pᵢ` off the
//! scan but nearest to its interior is a shape the similarity does not follow (an ear, a lip),
//! not missing data, and changes nothing. A vertex is anchored when it is fitted and
//! lies at least `2·K·ℓ` inside the fitted region (`s ·` its rest-frame geodesic distance to the
//! nearest vertex that is not fitted): the scan samples that vouch for it (within `K·ℓ`) are
//! then none of those that vouch for the region's edge (within `K·ℓ` of it), so an edge that
//! slid onto the scan's border does not carry its anchors along. (Where fewer than four are
//! anchored, a fitted region too thin to hold any, every fitted vertex predicts.)
//!
//! **Confidence** `cᵢ ∈ [0, 1]` turns an uncertainty `σᵢ` of the vertex's correspondence (a
//! length, relative to D) into `cᵢ = 1 / (1 + (σᵢ / σ₀)²)`, `σ₀ = g_p / 4` (`g_p` the projection
//! gate relative to D):
//!
//! ```text
//! σᵢ = σ_fit · (1 + (rᵢ + oᵢ) / R + min(dᵢ, g_p) / g_p + exp(−eᵢ / W)) · tᵢ
//! ```
//!
//! - `σ_fit`: the fit's own scale of misfit, the median surface error *before* the final
//!   projection over the face-area vertices (at least [`SIGMA_FIT_FLOOR`]): a fit that had to be
//!   projected far onto the scan is trusted less everywhere;
//! - `rᵢ = minₖ (r_ik + (1 − c_k) · R)`: the distance to the landmark evidence. Landmarks fix
//!   the correspondence *along* the surface; the dense fit only fixes it *across* the surface,
//!   so between landmarks a fit can slide, more the farther from them. `r_ik` is the rest-frame
//!   distance to landmark k relative to the source diagonal, and a landmark of confidence
//!   `c_k` counts `(1 − c_k) · R` farther away; `R` = [`LANDMARK_REACH`];
//! - `oᵢ`: the geodesic distance (rest frame, relative to the source diagonal) outside the
//!   fitted region: 0 for fitted vertices, growing into a hole or a crop;
//! - `dᵢ`: the distance of the vertex's position before the final projection to the scan (`g_p`
//!   where there is none within the TPS stages' gate): where the smooth fit disagrees with the
//!   scan;
//! - `eᵢ`: the geodesic depth inside the fitted region (rest frame, relative to the source
//!   diagonal; 0 outside it): a vertex at the edge of the data is held from one side only.
//!   `W` = [`EDGE_WIDTH`].
//!
//! - `tᵢ = ((λ̃ + ε) / (λᵢ + ε))²`, the tangential stability: distances to a surface pin a point
//!   along it only where the surface's normals turn (the stability analysis of point-to-plane
//!   ICP). `λᵢ` is the smallest eigenvalue of the mean `n nᵀ` of the source's rest normals at an
//!   even spatial sample (about [`STABILITY_SAMPLES`] points, one per grid cell) within [`STABILITY_RADIUS`] of the
//!   vertex: about 0 on a flat patch (a cheek, the forehead: a fit can slide there), up to ⅓
//!   where the normals turn every way (the nose, the eyes, the mouth). `λ̃` is its median over
//!   the source, so `tᵢ` is 1 at a typical vertex; ε = [`STABILITY_EPSILON`]. On the shared
//!   cases (`../shared/eval/quality.py`) it raised the Spearman correlation of (1 − confidence)
//!   with the true error from 0.579 to 0.608 and the least/most confident ratio from 4.10 to
//!   4.83; within single cases it rose on 6 of the 9 (ict_remesh_noisy/000 0.22 → 0.42,
//!   ict_scan_cropped/000 0.40 → 0.67) and fell on 2 (ict_remesh_noisy/001 0.56 → 0.29,
//!   ict_scan_expr/000 0.56 → 0.50).
//!
//! `cᵢ` falls monotonically with each of them. Everything is deterministic (no randomness, no
//! thread-count dependence).

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use glam::DVec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::Mesh;
use crate::bvh::Bvh;
use crate::correspondence::{Gates, Pair, SurfaceTarget, pair};
use crate::landmarks::LandmarkMatch;
use crate::metrics::{self, ErrorStats};
use crate::refine::RefineParams;
use crate::spatial::{PointTree, voxel_subsample};

/// Where a fitted vertex's position comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum Provenance {
    /// Pinned to scan data within the gates.
    Fitted = 0,
    /// No scan data (hole, crop, outside the scan): from the TPS / prior.
    Filled = 1,
    /// Scan data nearby but refused (border, normal disagreement, outlier).
    Rejected = 2,
}

impl Provenance {
    /// All, in code order.
    pub const ALL: [Provenance; 3] = [Provenance::Fitted, Provenance::Filled, Provenance::Rejected];

    /// The code of the GLB's `_FR_PROVENANCE` attribute (0 fitted, 1 filled, 2 rejected).
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The name used in `quality.json`.
    pub fn name(self) -> &'static str {
        match self {
            Provenance::Fitted => "fitted",
            Provenance::Filled => "filled",
            Provenance::Rejected => "rejected",
        }
    }

    /// The provenance of a name written by [`Provenance::name`].
    pub fn from_name(name: &str) -> Option<Provenance> {
        Provenance::ALL.into_iter().find(|p| p.name() == name)
    }
}

/// Colour of a confidence in linear RGB: red (0) → yellow (0.5) → green (1); what the GLB's
/// `COLOR_0` and the viewer's confidence shading show. Non-finite values are red.
pub fn confidence_color(c: f64) -> [f32; 3] {
    let c = if c.is_finite() { c.clamp(0.0, 1.0) as f32 } else { 0.0 };
    [(2.0 * (1.0 - c)).min(1.0), (2.0 * c).min(1.0), 0.0]
}

/// What quality needs of a registration.
pub struct QualityInput<'a> {
    /// The source (rest frame, topology).
    pub source: &'a Mesh,
    /// Final fitted positions (target frame), one per source vertex.
    pub fitted: &'a [DVec3],
    /// Positions before the final projection: after the refinement's TPS stages, before its
    /// surface passes (the seed positions in seed mode).
    pub pre_projection: &'a [DVec3],
    /// The prepared (cleaned) target.
    pub target: &'a SurfaceTarget<'a>,
    /// The landmark matches (their confidences).
    pub landmarks: &'a [LandmarkMatch],
}

/// Per source vertex, in the source's order. `quality.json` holds `provenance` and
/// `confidence`; the terms they come from are kept in memory only.
#[derive(Debug, Clone, Serialize)]
pub struct VertexQuality {
    /// Where its position comes from.
    pub provenance: Vec<Provenance>,
    /// Confidence in [0, 1] (module docs).
    pub confidence: Vec<f64>,
    /// Distance of its position before the final projection to the scan, relative to D
    /// (`None`: no scan point within the TPS stages' gate).
    #[serde(skip)]
    pub pre_projection_distance: Vec<Option<f64>>,
    /// Signed geodesic distance (source rest frame, relative to the source diagonal) to the edge
    /// of the fitted region: positive inside it, negative outside (`None`: no fitted vertex on
    /// its connected piece of the source).
    #[serde(skip)]
    pub edge_distance: Vec<Option<f64>>,
    /// Distance to the landmark evidence `rᵢ` (module docs), relative to the source diagonal
    /// (`None` without landmarks).
    #[serde(skip)]
    pub landmark_distance: Vec<Option<f64>>,
    /// Tangential stability `λᵢ` (module docs): the smallest eigenvalue of the mean `n nᵀ` of
    /// the source's rest normals around the vertex, in [0, ⅓].
    #[serde(skip)]
    pub stability: Vec<f64>,
    /// Correspondence uncertainty `σᵢ` (module docs), relative to D.
    #[serde(skip)]
    pub uncertainty: Vec<f64>,
}

/// One connected piece of filled or rejected vertices.
#[derive(Debug, Clone, Serialize)]
pub struct Region {
    /// `filled` or `rejected`.
    pub provenance: Provenance,
    /// Its vertices.
    pub vertices: usize,
    /// Share of the source's vertices.
    pub share: f64,
    /// Whether it reaches the source's border (a crop or the scan's edge) rather than lying
    /// inside the fitted face (a hole).
    pub at_border: bool,
    /// Where on the face, from its centroid in the source's rest frame (the face looking along
    /// +z with y up): "forehead", "chin", "+x side", "−x side" or "centre".
    pub place: &'static str,
    /// Centroid in the source's rest frame (source units).
    pub centroid_source_abs: [f64; 3],
    /// Mean confidence of its vertices.
    pub mean_confidence: f64,
}

/// Per-provenance summary and the pieces.
#[derive(Debug, Clone, Serialize)]
pub struct Regions {
    /// Vertices per provenance: fitted, filled, rejected.
    pub counts: ProvenanceCounts,
    /// Pieces of at least [`MIN_REGION_SHARE`] of the face, largest first.
    pub pieces: Vec<Region>,
}

/// Vertex counts per provenance.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ProvenanceCounts {
    /// Fitted vertices.
    pub fitted: usize,
    /// Filled vertices.
    pub filled: usize,
    /// Rejected vertices.
    pub rejected: usize,
}

/// The weakest landmark.
#[derive(Debug, Clone, Serialize)]
pub struct WorstLandmark {
    /// Its name.
    pub name: String,
    /// Its match's confidence.
    pub confidence: f64,
    /// Given by the user (confidence 1) rather than searched.
    pub given: bool,
}

/// The headline of a registration: `report.json`'s `summary`, `quality.json`'s `summary` and
/// the one-line summary `fr register` prints.
#[derive(Debug, Clone, Serialize)]
pub struct QualitySummary {
    /// Surface error of the fit *before* the final projection (after the refinement's TPS
    /// stages, before its surface passes; the seed in seed mode) over the face-area vertices,
    /// relative to D: the smooth fit's own distance to the scan, the figure that can fail.
    pub surface_error_before_projection: ErrorStats,
    /// Surface error of the output, after the final projection, relative to D (the same as
    /// `registration.surface_error`): small by construction where the surface passes put
    /// vertices onto the scan.
    pub surface_error_after_projection: ErrorStats,
    /// Share of the source's vertices that are fitted.
    pub fitted_share: f64,
    /// Share filled.
    pub filled_share: f64,
    /// Share rejected.
    pub rejected_share: f64,
    /// Mean per-vertex confidence.
    pub mean_confidence: f64,
    /// The scan's sample spacing ℓ where the face lies on it (module docs), relative to D.
    pub scan_spacing: f64,
    /// The landmark with the lowest confidence (`None` without landmarks).
    pub worst_landmark: Option<WorstLandmark>,
    /// One sentence per thing worth knowing: the registration's own warnings (the alignment's)
    /// then quality's (thresholds: [`WARN_FILLED_SHARE`], [`WARN_REJECTED_SHARE`],
    /// [`WARN_REGION_SHARE`], [`WARN_LANDMARK_CONFIDENCE`], [`WARN_PRE_PROJECTION_MEDIAN`]).
    pub warnings: Vec<String>,
}

/// Everything quality measured: `quality.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Quality {
    /// Per vertex.
    pub vertices: VertexQuality,
    /// The headline.
    pub summary: QualitySummary,
    /// Filled and rejected pieces.
    pub regions: Regions,
}

/// `K` of the module docs: how many scan edge lengths from a scan sample the scan vouches for
/// the surface. A point of a triangle lies within about one edge of a corner; a real scan's
/// triangles are irregular (edges up to about 1.5× the median), so 1.6 edges. (The shared
/// cases define their covered vertices the same way: within 1.6 median edges of a scan vertex.)
pub const COVERAGE_REACH: f64 = 1.6;
/// Anchored vertices whose rest→fitted similarity predicts where a covered vertex belongs
/// (module docs): about four vertex rings.
pub const NEIGHBOURHOOD: usize = 60;
/// Smallest piece listed in [`Regions::pieces`], as a share of the source's vertices.
pub const MIN_REGION_SHARE: f64 = 0.005;
/// A filled share above this warns.
pub const WARN_FILLED_SHARE: f64 = 0.10;
/// A rejected share above this warns (a complete scan refuses about a tenth of the face: the
/// bands along its own borders and the face's openings).
pub const WARN_REJECTED_SHARE: f64 = 0.25;
/// A single filled hole above this share warns.
pub const WARN_REGION_SHARE: f64 = 0.02;
/// A landmark whose match has less confidence than this warns.
pub const WARN_LANDMARK_CONFIDENCE: f64 = 0.5;
/// A median surface error before the final projection above this fraction of the projection
/// gate warns (the smooth fit is far from the scan: slid, or a noisy scan).
pub const WARN_PRE_PROJECTION_MEDIAN: f64 = 0.25;
/// `R` of the module docs: how far (relative to the source diagonal) from a landmark the
/// uncertainty doubles; about the spacing of the 68 iBUG landmarks over a face.
pub const LANDMARK_REACH: f64 = 0.05;
/// `W` of the module docs: the depth (relative to the source diagonal) into the fitted region
/// over which the edge term falls by e; about one vertex ring of a face model.
pub const EDGE_WIDTH: f64 = 0.01;
/// Least `σ_fit` (relative to D): below it a fit's distance to the scan is sampling noise.
pub const SIGMA_FIT_FLOOR: f64 = 1e-4;
/// The tangential stability's neighbourhood (module docs), relative to the source diagonal:
/// about a facial feature's size.
pub const STABILITY_RADIUS: f64 = 0.06;
/// The tangential stability's even spatial sample of the source (at most this many points).
pub const STABILITY_SAMPLES: usize = 2000;
/// ε of the tangential stability (module docs): from a flat patch to the most curved place
/// the uncertainty changes by at most ((⅓ + ε) / ε)² ≈ 4.5.
pub const STABILITY_EPSILON: f64 = 0.3;

/// Measures provenance, confidence, regions and the headline of a fit. `refine` gives the
/// gates (its projection and TPS gates, normal angle, border rule), `face_gate` the face-area
/// gate of the surface errors (relative to D). `warnings` are the registration's own, put
/// first in the summary's list.
pub fn assess(input: &QualityInput, refine: &RefineParams, face_gate: f64, warnings: &[String]) -> Quality {
    let t = input.target;
    let diag = t.mesh.bounds().diagonal();
    let src_diag = input.source.bounds().diagonal().max(f64::MIN_POSITIVE);
    // The source's edges, for the geodesic distances and the pieces.
    let nb = input.source.vertex_neighbors();
    let (provenance, spacing_abs) = classify(input, refine, diag, &nb);
    let pre = pre_projection_distances(input, refine, diag);
    let edge = edge_distances(input.source, &nb, &provenance, src_diag);
    let landmark_distance = landmark_distances(input.source, input.landmarks, src_diag);
    let stability = tangential_stability(input.source, src_diag);
    let typical = median(&mut stability.clone());
    let before = metrics::surface_error(input.pre_projection, t.bvh, &t.mesh.triangles, t.border, face_gate, diag).stats;
    let g_p = refine.projection_max_distance.max(f64::MIN_POSITIVE);
    let sigma_fit = before.median.max(SIGMA_FIT_FLOOR);
    let uncertainty: Vec<f64> = (0..provenance.len())
        .map(|i| {
            let outside = edge[i].map_or(1.0, |e| (-e).max(0.0));
            let inside = edge[i].map_or(0.0, |e| e.max(0.0));
            let r = landmark_distance[i].unwrap_or(0.0);
            let t = ((typical + STABILITY_EPSILON) / (stability[i] + STABILITY_EPSILON)).powi(2);
            sigma_fit * (1.0 + (r + outside) / LANDMARK_REACH + pre[i].map_or(1.0, |d| d.min(g_p) / g_p) + (-inside / EDGE_WIDTH).exp()) * t
        })
        .collect();
    let confidence = uncertainty.iter().map(|s| 1.0 / (1.0 + (s / (0.25 * g_p)).powi(2))).collect();
    let vertices = VertexQuality { provenance, confidence, pre_projection_distance: pre, edge_distance: edge, landmark_distance, stability, uncertainty };
    let regions = regions(input.source, &nb, &vertices);
    let after = metrics::surface_error(input.fitted, t.bvh, &t.mesh.triangles, t.border, face_gate, diag).stats;
    let summary = summarize(input, refine, &vertices, &regions, [before, after], spacing_abs / diag.max(f64::MIN_POSITIVE), warnings);
    Quality { vertices, summary, regions }
}

/// The tangential stability `λᵢ` of every source vertex (module docs): the smallest eigenvalue
/// of the mean `n nᵀ` over the even sample's rest normals within [`STABILITY_RADIUS`] ×
/// `src_diag` (0 where none is: no turn, no pin).
fn tangential_stability(source: &Mesh, src_diag: f64) -> Vec<f64> {
    let normals = source.vertex_normals();
    let sample = voxel_subsample(&source.positions, STABILITY_SAMPLES);
    let tree = PointTree::new(&sample.iter().map(|&i| source.positions[i as usize]).collect::<Vec<_>>());
    let radius = STABILITY_RADIUS * src_diag;
    source
        .positions
        .par_iter()
        .map(|&p| {
            let near = tree.within(p, radius);
            if near.is_empty() {
                return 0.0;
            }
            let mut m = nalgebra::Matrix3::<f64>::zeros();
            for &j in &near {
                let n = normals[sample[j as usize] as usize];
                let v = nalgebra::Vector3::new(n.x, n.y, n.z);
                m += v * v.transpose();
            }
            let e = (m / near.len() as f64).symmetric_eigenvalues();
            e.min().max(0.0)
        })
        .collect()
}

/// Provenance per vertex and the scan spacing ℓ (target units), module docs.
fn classify(input: &QualityInput, rp: &RefineParams, diag: f64, nb: &[Vec<u32>]) -> (Vec<Provenance>, f64) {
    let (t, source, x) = (input.target, input.source, input.fitted);
    let gates = Gates { distance_abs: rp.projection_max_distance * diag, cos_min: rp.max_normal_angle.cos(), reject_border: rp.reject_border };
    // The scan's samples: its vertices that a triangle uses.
    let mut used = vec![false; t.mesh.positions.len()];
    for &v in t.mesh.triangles.iter().flatten() {
        used[v as usize] = true;
    }
    let samples: Vec<DVec3> = t.mesh.positions.iter().zip(&used).filter(|&(_, &u)| u).map(|(&p, _)| p).collect();
    let sample_border: Vec<bool> = t.border.iter().zip(&used).filter(|&(_, &u)| u).map(|(&b, _)| b).collect();
    // Every scan vertex near the fitted surface, with its closest point there.
    let fitted_bvh = Bvh::new(x, &source.triangles);
    let near = fitted_bvh.closest_points(&t.mesh.positions, rp.max_distance.max(rp.projection_max_distance) * diag);
    let spacing = scan_spacing(t.mesh, &near, gates.distance_abs);
    let reach = COVERAGE_REACH * spacing;
    // Fit → scan: a scan sample within K·ℓ.
    let scan_tree = PointTree::new(&samples);
    let near_scan: Vec<bool> = x.par_iter().map(|&p| scan_tree.nearest(p).is_some_and(|(_, d2)| d2.sqrt() <= reach)).collect();
    // Scan → fit: the scan vertices within K·ℓ of the fitted surface, carried to the source's
    // rest frame.
    let rest: Vec<DVec3> = near
        .iter()
        .zip(&used)
        .filter_map(|(h, &u)| h.filter(|h| u && h.distance <= reach))
        .map(|h| {
            let [a, b, c] = source.triangles[h.triangle as usize].map(|v| source.positions[v as usize]);
            h.barycentric.x * a + h.barycentric.y * b + h.barycentric.z * c
        })
        .collect();
    let rest_reach = reach / edge_stretch(source, x);
    let rest_tree = PointTree::new(&rest);
    let normals = source.vertex_normals_at(x);
    let provenance = (0..x.len())
        .into_par_iter()
        .map(|i| {
            let mapped = rest_tree.nearest(source.positions[i]).is_some_and(|(_, d2)| d2.sqrt() <= rest_reach);
            if !(near_scan[i] && mapped) {
                return Provenance::Filled;
            }
            match pair(x[i], normals[i], t, &gates) {
                Pair::Accepted { .. } => Provenance::Fitted,
                Pair::Far | Pair::Normal | Pair::Border => Provenance::Rejected,
            }
        })
        .collect();
    (predicted_filled(source, x, provenance, (&scan_tree, &sample_border), (reach, rest_reach), nb), spacing)
}

/// ℓ of the module docs (target units): the median edge length of the scan triangles whose
/// corners all lie within `gate_abs` of the fitted surface (`near`: each scan vertex's closest
/// fitted point); of all the scan's triangles when none does. 0 for a scan without triangles.
fn scan_spacing(scan: &Mesh, near: &[Option<crate::bvh::ClosestPoint>], gate_abs: f64) -> f64 {
    let on_face = |f: &[u32; 3]| f.iter().all(|&v| near[v as usize].is_some_and(|h| h.distance <= gate_abs));
    let lengths = |keep: &dyn Fn(&[u32; 3]) -> bool| -> Vec<f64> {
        scan.triangles
            .iter()
            .filter(|f| keep(f))
            .flat_map(|f| {
                let [a, b, c] = f.map(|v| scan.positions[v as usize]);
                [a.distance(b), b.distance(c), c.distance(a)]
            })
            .collect()
    };
    let mut l = lengths(&on_face);
    if l.is_empty() {
        l = lengths(&|_| true);
    }
    median(&mut l)
}

/// The covered vertices whose anchored neighbourhood puts them beyond `reach` of every scan
/// sample, off the scan's border (`on_border`: per sample of `scan_tree`), become `filled`
/// (module docs).
fn predicted_filled(
    source: &Mesh,
    x: &[DVec3],
    mut provenance: Vec<Provenance>,
    (scan_tree, on_border): (&PointTree, &[bool]),
    (reach, rest_reach): (f64, f64),
    nb: &[Vec<u32>],
) -> Vec<Provenance> {
    let mut anchored = anchored(source, nb, &provenance, 2.0 * rest_reach);
    if anchored.len() < 4 {
        // A fitted region too thin to hold anchors: every fitted vertex predicts.
        anchored = (0..x.len() as u32).filter(|&i| provenance[i as usize] == Provenance::Fitted).collect();
    }
    if anchored.len() < 4 {
        return provenance;
    }
    let rest_tree = PointTree::new(&anchored.iter().map(|&i| source.positions[i as usize]).collect::<Vec<_>>());
    let filled: Vec<usize> = (0..x.len())
        .into_par_iter()
        .filter(|&i| provenance[i] != Provenance::Filled)
        .filter(|&i| {
            let near = rest_tree.nearest_n(source.positions[i], NEIGHBOURHOOD);
            let (from, to): (Vec<DVec3>, Vec<DVec3>) = near.iter().map(|&(k, _)| anchored[k as usize] as usize).map(|v| (source.positions[v], x[v])).unzip();
            let Ok(sim) = crate::rigid::umeyama(&from, &to, None) else { return false };
            scan_tree.nearest(sim.apply(source.positions[i])).is_some_and(|(k, d2)| d2.sqrt() > reach && on_border[k as usize])
        })
        .collect();
    for i in filled {
        provenance[i] = Provenance::Filled;
    }
    provenance
}

/// The anchored vertices (module docs): fitted, and at least `rest_depth` (rest-frame geodesic
/// distance over the edges `nb`) from every vertex that is not; all fitted ones when none is not.
fn anchored(source: &Mesh, nb: &[Vec<u32>], provenance: &[Provenance], rest_depth: f64) -> Vec<u32> {
    let not_fitted: Vec<bool> = provenance.iter().map(|&p| p != Provenance::Fitted).collect();
    let depth = dijkstra(source, nb, &not_fitted);
    (0..provenance.len() as u32).filter(|&i| provenance[i as usize] == Provenance::Fitted && depth[i as usize].is_none_or(|d| d >= rest_depth)).collect()
}

/// `s` of the module docs: the median ratio of fitted to rest edge length over the source's
/// triangle edges (1 when there are none or the rest edges are all zero).
fn edge_stretch(source: &Mesh, x: &[DVec3]) -> f64 {
    let mut ratios: Vec<f64> = source
        .triangles
        .iter()
        .flat_map(|t| [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])])
        .filter_map(|(a, b)| {
            let r = source.positions[a as usize].distance(source.positions[b as usize]);
            (r > 0.0).then(|| x[a as usize].distance(x[b as usize]) / r)
        })
        .collect();
    let s = median(&mut ratios);
    if s > 0.0 && s.is_finite() { s } else { 1.0 }
}

/// The median (upper middle element) of `v`, reordering it; 0 when empty.
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let k = v.len() / 2;
    *v.select_nth_unstable_by(k, f64::total_cmp).1
}

/// Distance of each position before the final projection to the scan, relative to D, within
/// the TPS stages' gate.
fn pre_projection_distances(input: &QualityInput, rp: &RefineParams, diag: f64) -> Vec<Option<f64>> {
    let gate = rp.max_distance.max(rp.projection_max_distance) * diag;
    input.target.bvh.closest_points(input.pre_projection, gate).into_iter().map(|h| h.map(|h| h.distance / diag)).collect()
}

/// Signed geodesic distance (edge lengths in the rest frame / `src_diag`) to the edge of the
/// fitted region: multi-source Dijkstra from the fitted vertices over the others and from the
/// others over the fitted ones.
fn edge_distances(source: &Mesh, nb: &[Vec<u32>], provenance: &[Provenance], src_diag: f64) -> Vec<Option<f64>> {
    let fitted: Vec<bool> = provenance.iter().map(|&p| p == Provenance::Fitted).collect();
    let outside = dijkstra(source, nb, &fitted);
    let inside = dijkstra(source, nb, &fitted.iter().map(|f| !f).collect::<Vec<_>>());
    (0..provenance.len())
        .map(|i| {
            if fitted[i] {
                // Everything fitted: as deep inside as the face allows.
                Some(inside[i].map_or(f64::INFINITY, |d| d / src_diag))
            } else {
                outside[i].map(|d| -d / src_diag)
            }
        })
        .collect()
}

/// Shortest path length (over mesh edges, rest frame) from any `seed` vertex, `None` when none
/// is reachable. Ties are resolved by vertex index, so the result does not depend on threads.
fn dijkstra(source: &Mesh, nb: &[Vec<u32>], seed: &[bool]) -> Vec<Option<f64>> {
    #[derive(PartialEq)]
    struct Key(f64);
    impl Eq for Key {}
    impl Ord for Key {
        fn cmp(&self, o: &Self) -> std::cmp::Ordering {
            self.0.total_cmp(&o.0)
        }
    }
    impl PartialOrd for Key {
        fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
            Some(self.cmp(o))
        }
    }
    let mut dist: Vec<Option<f64>> = seed.iter().map(|&s| s.then_some(0.0)).collect();
    let mut heap: BinaryHeap<Reverse<(Key, u32)>> = (0..seed.len() as u32).filter(|&i| seed[i as usize]).map(|i| Reverse((Key(0.0), i))).collect();
    while let Some(Reverse((Key(d), i))) = heap.pop() {
        if dist[i as usize].is_some_and(|x| x < d) {
            continue;
        }
        for &j in &nb[i as usize] {
            let nd = d + source.positions[i as usize].distance(source.positions[j as usize]);
            if dist[j as usize].is_none_or(|x| nd < x) {
                dist[j as usize] = Some(nd);
                heap.push(Reverse((Key(nd), j)));
            }
        }
    }
    dist
}

/// `rᵢ` of the module docs per vertex (`None` without landmarks).
fn landmark_distances(source: &Mesh, landmarks: &[LandmarkMatch], src_diag: f64) -> Vec<Option<f64>> {
    let lm: Vec<(DVec3, f64)> =
        landmarks.iter().filter_map(|m| source.positions.get(m.vertex as usize).map(|&p| (p, (1.0 - m.confidence.clamp(0.0, 1.0)) * LANDMARK_REACH))).collect();
    source.positions.par_iter().map(|&p| lm.iter().map(|&(q, extra)| p.distance(q) / src_diag + extra).min_by(f64::total_cmp)).collect()
}

/// Connected pieces of filled / rejected vertices (over the source's edges), largest first.
fn regions(source: &Mesh, nb: &[Vec<u32>], v: &VertexQuality) -> Regions {
    let n = v.provenance.len();
    let mut counts = ProvenanceCounts::default();
    for p in &v.provenance {
        match p {
            Provenance::Fitted => counts.fitted += 1,
            Provenance::Filled => counts.filled += 1,
            Provenance::Rejected => counts.rejected += 1,
        }
    }
    let border = source.border_vertices();
    let bounds = source.bounds();
    let (centre, half) = (bounds.center(), 0.5 * bounds.size());
    let mut seen = vec![false; n];
    let mut pieces = Vec::new();
    for start in 0..n {
        if seen[start] || v.provenance[start] == Provenance::Fitted {
            continue;
        }
        let kind = v.provenance[start];
        let (mut stack, mut members) = (vec![start], Vec::new());
        seen[start] = true;
        while let Some(i) = stack.pop() {
            members.push(i);
            for &j in &nb[i] {
                let j = j as usize;
                if !seen[j] && v.provenance[j] == kind {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        if (members.len() as f64) < MIN_REGION_SHARE * n as f64 {
            continue;
        }
        let c = members.iter().map(|&i| source.positions[i]).sum::<DVec3>() / members.len() as f64;
        pieces.push(Region {
            provenance: kind,
            vertices: members.len(),
            share: members.len() as f64 / n as f64,
            at_border: members.iter().any(|&i| border[i]),
            place: place((c - centre) / half.max(DVec3::splat(f64::MIN_POSITIVE))),
            centroid_source_abs: c.to_array(),
            mean_confidence: members.iter().map(|&i| v.confidence[i]).sum::<f64>() / members.len() as f64,
        });
    }
    pieces.sort_by_key(|p| std::cmp::Reverse(p.vertices));
    Regions { counts, pieces }
}

/// Names where an offset from the face's centre (in half-extents of the source's box) lies.
fn place(o: DVec3) -> &'static str {
    if o.x.abs().max(o.y.abs()) < 0.2 {
        "centre"
    } else if o.y.abs() >= o.x.abs() {
        if o.y > 0.0 { "forehead" } else { "chin" }
    } else if o.x > 0.0 {
        "+x side"
    } else {
        "−x side"
    }
}

/// The headline: errors before and after the final projection, shares, the worst landmark,
/// warnings (the registration's own first).
fn summarize(
    input: &QualityInput,
    rp: &RefineParams,
    v: &VertexQuality,
    regions: &Regions,
    [before, after]: [ErrorStats; 2],
    scan_spacing: f64,
    warnings: &[String],
) -> QualitySummary {
    let n = v.provenance.len().max(1) as f64;
    let worst_landmark = input.landmarks.iter().min_by(|a, b| a.confidence.total_cmp(&b.confidence)).map(|m| WorstLandmark {
        name: m.name.clone(),
        confidence: m.confidence,
        given: m.given,
    });
    let c = regions.counts;
    let mut s = QualitySummary {
        surface_error_before_projection: before,
        surface_error_after_projection: after,
        fitted_share: c.fitted as f64 / n,
        filled_share: c.filled as f64 / n,
        rejected_share: c.rejected as f64 / n,
        mean_confidence: v.confidence.iter().sum::<f64>() / n,
        scan_spacing,
        worst_landmark,
        warnings: warnings.to_vec(),
    };
    let own = quality_warnings(&s, regions, rp);
    s.warnings.extend(own);
    s
}

/// Quality's warnings about a summary (thresholds in the `WARN_*` constants).
fn quality_warnings(s: &QualitySummary, regions: &Regions, rp: &RefineParams) -> Vec<String> {
    let pct = |x: f64| format!("{:.0} %", 100.0 * x);
    let mut w = Vec::new();
    let filled: Vec<&Region> = regions.pieces.iter().filter(|r| r.provenance == Provenance::Filled).collect();
    if s.filled_share > WARN_FILLED_SHARE {
        let crops: Vec<&str> = dedup(filled.iter().filter(|r| r.at_border).map(|r| r.place));
        let why = if crops.is_empty() { "the scan has holes".to_string() } else { format!("the scan is cropped at the {}", crops.join(" and the ")) };
        w.push(format!("{} of the face was filled: {why}", pct(s.filled_share)));
    }
    for r in filled.iter().filter(|r| !r.at_border && r.share > WARN_REGION_SHARE) {
        w.push(format!("a hole in the scan at the {} ({} of the face) was filled from the TPS", r.place, pct(r.share)));
    }
    if s.rejected_share > WARN_REJECTED_SHARE {
        w.push(format!("{} of the face had scan data that the gates refused (the scan's border, normals that disagree, outliers)", pct(s.rejected_share)));
    }
    if let Some(l) = s.worst_landmark.as_ref().filter(|l| l.confidence < WARN_LANDMARK_CONFIDENCE) {
        w.push(format!("landmark {} was found with confidence {:.2}: check it", l.name, l.confidence));
    }
    let e = s.surface_error_before_projection;
    if e.count > 0 && e.median > WARN_PRE_PROJECTION_MEDIAN * rp.projection_max_distance {
        w.push(format!("before the final projection the fit lies {:.3} % of D from the scan (median): a noisy scan, or a fit that slid", 100.0 * e.median));
    }
    w
}

/// The distinct items, in first-seen order.
fn dedup<'a>(items: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for i in items {
        if !out.contains(&i) {
            out.push(i);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An `n × n` grid over `[x0, x1] × [x0, x1]` in the plane z = 0, facing +z, keeping only
    /// the cells `keep` accepts (by cell centre).
    fn grid(n: usize, x0: f64, x1: f64, keep: impl Fn(f64, f64) -> bool) -> Mesh {
        let at = |k: usize| x0 + (x1 - x0) * k as f64 / (n - 1) as f64;
        let positions: Vec<DVec3> = (0..n * n).map(|k| DVec3::new(at(k % n), at(k / n), 0.0)).collect();
        let mut triangles = Vec::new();
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let c = 0.5 * (at(i) + at(i + 1));
                let d = 0.5 * (at(j) + at(j + 1));
                if keep(c, d) {
                    let a = (j * n + i) as u32;
                    triangles.push([a, a + 1, a + n as u32 + 1]);
                    triangles.push([a, a + n as u32 + 1, a + n as u32]);
                }
            }
        }
        Mesh::new(positions, triangles)
    }

    /// The tangential stability: 0 on a plane (every normal the same: nothing pins a point
    /// along it), positive where a bump turns the normals, never above ⅓.
    #[test]
    fn a_flat_patch_is_less_stable_than_a_bump() {
        let mut m = grid(41, -1.0, 1.0, |_, _| true);
        let flat = tangential_stability(&m, m.bounds().diagonal());
        assert!(flat.iter().all(|&l| l.abs() < 1e-12), "a plane: {:?}", flat.iter().cloned().fold(0.0, f64::max));
        for p in &mut m.positions {
            p.z = 0.3 * (-(p.x * p.x + p.y * p.y) / 0.05).exp();
        }
        let diag = m.bounds().diagonal();
        let bump = tangential_stability(&m, diag);
        let centre = m.positions.iter().position(|p| p.x.abs() < 1e-9 && p.y.abs() < 1e-9).unwrap();
        let corner = 0;
        assert!(bump[corner] < 1e-6, "the far corner is flat: {}", bump[corner]);
        assert!(bump[centre] > 0.05 && bump[centre] <= 1.0 / 3.0 + 1e-12, "the bump: {}", bump[centre]);
    }

    /// The scan: the plane over [-1, 0.6]² (cropped at +x, +y) with a square hole around
    /// (-0.3, -0.3); the source: [-1, 1]² on it.
    fn assess_on_plane(pre_offset: impl Fn(DVec3) -> f64, landmarks: &[LandmarkMatch]) -> Quality {
        let target = grid(81, -1.0, 0.6, |x, y| !((x + 0.3).abs() < 0.2 && (y + 0.3).abs() < 0.2));
        let source = grid(41, -1.0, 1.0, |_, _| true);
        let bvh = Bvh::from_mesh(&target);
        let (face_normals, border) = (target.face_normals(), target.border_vertices());
        let rt = SurfaceTarget { mesh: &target, bvh: &bvh, face_normals: &face_normals, border: &border };
        let pre: Vec<DVec3> = source.positions.iter().map(|&p| p + DVec3::Z * pre_offset(p)).collect();
        let input = QualityInput { source: &source, fitted: &source.positions, pre_projection: &pre, target: &rt, landmarks };
        assess(&input, &RefineParams::default(), 0.02, &["the alignment's own".to_string()])
    }

    fn vertex_at(q: &Quality, x: f64, y: f64) -> usize {
        // The source grid: 41 × 41 over [-1, 1]², step 0.05.
        let k = |v: f64| ((v + 1.0) / 0.05).round() as usize;
        let i = k(y) * 41 + k(x);
        assert!(i < q.vertices.provenance.len());
        i
    }

    #[test]
    fn holes_and_crops_are_filled_the_rest_fitted_and_the_scan_border_rejected() {
        let q = assess_on_plane(|_| 0.0, &[]);
        let p = |x, y| q.vertices.provenance[vertex_at(&q, x, y)];
        assert_eq!(p(-0.7, 0.0), Provenance::Fitted);
        assert_eq!(p(0.2, 0.3), Provenance::Fitted);
        assert_eq!(p(-0.3, -0.3), Provenance::Filled, "the hole");
        assert_eq!(p(0.9, 0.0), Provenance::Filled, "cropped at +x");
        assert_eq!(p(0.0, 0.9), Provenance::Filled, "cropped at +y");
        // Data on the scan's own border (the crop line x = 0.6) is refused by reject_border.
        assert_eq!(p(0.6, 0.0), Provenance::Rejected);
        let c = q.regions.counts;
        assert_eq!(c.fitted + c.filled + c.rejected, 41 * 41);
        assert!((q.summary.filled_share - c.filled as f64 / (41.0 * 41.0)).abs() < 1e-12);
        // The crop is one piece at the border, the hole one piece inside.
        let filled: Vec<&Region> = q.regions.pieces.iter().filter(|r| r.provenance == Provenance::Filled).collect();
        assert!(filled.iter().any(|r| r.at_border && r.share > 0.2), "{filled:?}");
        assert!(filled.iter().any(|r| !r.at_border && r.place != "centre" && r.vertices == 49), "{filled:?}");
        assert!(q.summary.warnings.iter().any(|w| w.contains("was filled: the scan is cropped at the")), "{:?}", q.summary.warnings);
        assert!(q.summary.warnings.iter().any(|w| w.contains("a hole in the scan")), "{:?}", q.summary.warnings);
        assert_eq!(q.summary.warnings[0], "the alignment's own", "the registration's own warnings first");
    }

    #[test]
    fn confidence_falls_with_the_distance_before_projection_and_into_a_hole() {
        let q = assess_on_plane(|p| if p.x < -0.5 && p.y > 0.2 { 0.004 * (p.y - 0.2) } else { 0.0 }, &[]);
        let c = |x, y| q.vertices.confidence[vertex_at(&q, x, y)];
        assert!(q.vertices.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
        // Farther off the scan before the projection: less confident (same edge distance).
        assert!(c(-0.7, 0.3) > c(-0.7, 0.4) && c(-0.7, 0.4) > c(-0.7, 0.5), "{} {} {}", c(-0.7, 0.3), c(-0.7, 0.4), c(-0.7, 0.5));
        // Deeper into the crop: less confident; any filled vertex below the fitted interior.
        assert!(c(0.7, 0.0) > c(0.85, 0.0) && c(0.85, 0.0) > c(1.0, 0.0));
        assert!(c(-0.3, -0.3) < c(-0.8, -0.8));
        // The headline's figure before the projection sees the offset; after it, none.
        assert!(q.summary.surface_error_before_projection.max > 0.0);
        assert!(q.summary.surface_error_after_projection.max < 1e-12);
    }

    #[test]
    fn a_weak_landmark_lowers_the_confidence_around_it_and_warns() {
        let lm = |name: &str, vertex: usize, confidence: f64| LandmarkMatch {
            name: name.into(),
            vertex: vertex as u32,
            target: crate::landmarks::TargetLandmark { name: name.into(), position: [0.0; 3], triangle: None, barycentric: None },
            residual_abs: 0.0,
            region_rmse_abs: 0.0,
            moved_abs: 0.0,
            confidence,
            regions: Vec::new(),
            given: false,
            fitted: None,
        };
        // The fit is 0.004 off the scan everywhere before the projection: σ_fit is not zero.
        let plain = assess_on_plane(|_| 0.004, &[]);
        let (a, b) = (vertex_at(&plain, -0.8, 0.0), vertex_at(&plain, 0.3, 0.3));
        let q = assess_on_plane(|_| 0.004, &[lm("weak", a, 0.2), lm("good", b, 1.0)]);
        let c = &q.vertices.confidence;
        // On its landmark a weak landmark's vertex is less confident than a good one's, and the
        // confidence falls with the distance from the good landmark.
        assert!(c[a] < 0.8 * c[b], "weak {} good {}", c[a], c[b]);
        let (near, far) = (vertex_at(&q, 0.3, 0.1), vertex_at(&q, 0.3, -0.3));
        assert!(c[b] > c[near] && c[near] > c[far], "{} {} {}", c[b], c[near], c[far]);
        assert_eq!(q.vertices.landmark_distance[b], Some(0.0));
        assert!(plain.vertices.landmark_distance.iter().all(Option::is_none));
        let w = q.summary.worst_landmark.as_ref().unwrap();
        assert_eq!((w.name.as_str(), w.confidence), ("weak", 0.2));
        assert!(q.summary.warnings.iter().any(|w| w.contains("landmark weak")));
    }

    #[test]
    fn a_part_squeezed_onto_the_crop_is_filled_not_fitted() {
        // The scan ends at x = 0.6 (its vertices beyond are unused); the fit squeezed the
        // source's x > 0.5 into [0.5, 0.625], so every vertex lies within reach of a scan
        // vertex. Those it put on the scan's border (x ≥ 0.85, pairs refused) are filled where
        // their anchored neighbourhood puts them.
        let target = grid(81, -1.0, 1.0, |x, _| x < 0.6);
        let source = grid(41, -1.0, 1.0, |_, _| true);
        let bvh = Bvh::from_mesh(&target);
        let (face_normals, border) = (target.face_normals(), target.border_vertices());
        let rt = SurfaceTarget { mesh: &target, bvh: &bvh, face_normals: &face_normals, border: &border };
        let squeeze = |p: DVec3| if p.x > 0.5 { DVec3::new(0.5 + 0.25 * (p.x - 0.5), p.y, 0.0) } else { p };
        let fitted: Vec<DVec3> = source.positions.iter().map(|&p| squeeze(p)).collect();
        let input = QualityInput { source: &source, fitted: &fitted, pre_projection: &fitted, target: &rt, landmarks: &[] };
        let q = assess(&input, &RefineParams::default(), 0.02, &[]);
        assert!(q.summary.filled_share > 0.1, "{}", q.summary.filled_share);
        let reach = COVERAGE_REACH * q.summary.scan_spacing * target.bounds().diagonal();
        let tree = PointTree::new(&target.positions.iter().copied().filter(|p| p.x <= 0.6 + 1e-9).collect::<Vec<_>>());
        for (i, p) in source.positions.iter().enumerate() {
            assert!(tree.nearest(fitted[i]).unwrap().1.sqrt() <= reach, "vertex {i} is near the scan");
            let k = q.vertices.provenance[i];
            if p.x >= 0.85 {
                assert_eq!(k, Provenance::Filled, "x = {}", p.x);
            } else if p.x.abs() <= 0.45 && p.y.abs() <= 0.9 {
                assert_eq!(k, Provenance::Fitted, "x = {}", p.x);
            }
        }
        assert!(q.summary.warnings.iter().any(|w| w.contains("was filled: the scan is cropped at the +x side")), "{:?}", q.summary.warnings);
    }

    #[test]
    fn a_band_squeezed_onto_the_crop_with_the_fitted_edge_beside_it_is_filled() {
        // The scan ends at x = 0.6; the fit squeezed the source's x > 0.4 to a quarter, into
        // [0.4, 0.55]: every vertex lies on the scan, clear of its border triangles, so every
        // pair is accepted, and the fitted vertices next to the band were squeezed with it (the
        // nearest fitted vertices put the band on the scan too). The anchored ones (deeper
        // than 2·K·ℓ into the fitted region) were not: every vertex beyond the crop by more
        // than K·ℓ (x ≥ 0.65) is filled.
        let target = grid(81, -1.0, 1.0, |x, _| x < 0.6);
        let source = grid(41, -1.0, 1.0, |_, _| true);
        let bvh = Bvh::from_mesh(&target);
        let (face_normals, border) = (target.face_normals(), target.border_vertices());
        let rt = SurfaceTarget { mesh: &target, bvh: &bvh, face_normals: &face_normals, border: &border };
        let squeeze = |p: DVec3| if p.x > 0.4 { DVec3::new(0.4 + 0.25 * (p.x - 0.4), p.y, 0.0) } else { p };
        let fitted: Vec<DVec3> = source.positions.iter().map(|&p| squeeze(p)).collect();
        let input = QualityInput { source: &source, fitted: &fitted, pre_projection: &fitted, target: &rt, landmarks: &[] };
        let q = assess(&input, &RefineParams::default(), 0.02, &[]);
        let reach = COVERAGE_REACH * q.summary.scan_spacing * target.bounds().diagonal();
        assert!(0.6 + reach < 0.65, "reach {reach}");
        for (i, p) in source.positions.iter().enumerate() {
            let k = q.vertices.provenance[i];
            if p.x >= 0.65 {
                assert_eq!(k, Provenance::Filled, "({}, {})", p.x, p.y);
            } else if p.x.abs() <= 0.35 && p.y.abs() <= 0.9 {
                assert_eq!(k, Provenance::Fitted, "({}, {})", p.x, p.y);
            }
        }
    }

    #[test]
    fn provenance_names_and_codes_round_trip() {
        for p in Provenance::ALL {
            assert_eq!(Provenance::from_name(p.name()), Some(p));
            assert_eq!(Provenance::ALL[p.code() as usize], p);
            assert_eq!(serde_json::to_value(p).unwrap(), p.name());
        }
        assert_eq!(Provenance::from_name("guessed"), None);
    }
}

//! A statistical face prior for every source face: a template face with a linear shape basis
//! (identity modes and expression blendshapes) whose modes are carried onto any source topology.
//!
//! The fit that follows the anatomy instead of sliding over the surface needs a model of what
//! faces look like ([`crate::basis`]). A source that comes with its own modes uses them
//! (`--src-basis`); every other source borrows the prior's: the template is registered onto the
//! source with fr's own pipeline (the source's landmarks, matched by name, given as target
//! landmarks), and each source vertex takes the modes of its closest point on the fitted
//! template, barycentrically interpolated and mapped by the registration's similarity
//! (rotation and scale; deltas are vectors). Vertices far from the fitted template (a neck,
//! the back of a head, inner mouth geometry the template lacks) take the modes with a weight
//! that falls smoothly to zero:
//!
//! ```text
//! Bₖ(v) = w(d) · s R Σⱼ βⱼ Tₖ(tⱼ),   w(d) = 1 for d ≤ r₀,  ½(1 + cos π (d − r₀)/(r₁ − r₀)) up to r₁,  0 beyond
//! ```
//!
//! with d the distance to the fitted template and r₀, r₁ relative to the source's diagonal.
//! Deltas are rounded to `f32` (the precision the prior is stored in), so a transfer and its
//! cached copy are the same basis bit for bit. This module does no file I/O: the built-in
//! prior and the cache are in [`crate::io::prior`].

use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

use crate::basis::ShapeBasis;
use crate::bvh::Bvh;
use crate::landmarks::{SourceLandmark, TargetLandmark};
use crate::pipeline::{self, InputNames, RegisterInput, RegisterParams};
use crate::{Error, Mesh, Result};

/// A template face with its shape basis and landmarks.
#[derive(Debug, Clone)]
pub struct FacePrior {
    /// What the prior is (written into reports).
    pub name: String,
    /// The template's rest shape.
    pub template: Mesh,
    /// Its landmarks (vertex ids), matched to a source's by name.
    pub landmarks: Vec<SourceLandmark>,
    /// Its modes, on the template's vertices (template units).
    pub basis: ShapeBasis,
}

pub use crate::basis::{IDENTITY_MODE_PREFIX, is_identity_mode};

/// The expression blendshapes of a prior's basis (or of its transfer onto a source): every mode
/// but the identity modes, in order.
pub fn expression_modes(basis: &ShapeBasis) -> ShapeBasis {
    select_modes(basis, |n| !is_identity_mode(n))
}

/// The identity modes of a prior's basis (or of its transfer onto a source), in order: the
/// shape of a neutral face.
pub fn identity_modes(basis: &ShapeBasis) -> ShapeBasis {
    select_modes(basis, is_identity_mode)
}

fn select_modes(basis: &ShapeBasis, keep: impl Fn(&str) -> bool) -> ShapeBasis {
    let (names, deltas) = basis.names.iter().zip(&basis.deltas).filter(|(n, _)| keep(n)).map(|(n, d)| (n.clone(), d.clone())).unzip();
    ShapeBasis { names, deltas }
}

/// Parameters of carrying a prior onto a source.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TransferParams {
    /// Distance to the fitted template up to which a source vertex takes the full modes,
    /// relative to the source's diagonal. Default 0.01.
    pub full_weight_distance: f64,
    /// Distance beyond which it takes none, relative to the source's diagonal. Default 0.05.
    pub zero_weight_distance: f64,
    /// Fewest landmark names the source must share with the template to give them as target
    /// landmarks; with fewer the template is aligned automatically. Default 4.
    pub min_shared_landmarks: usize,
    /// Names of the shared landmarks given to the template's fit; the other shared ones are
    /// searched. Default: the iBUG points that every annotation convention places on the same
    /// anatomy — nose, eyes, mouth (`ibug_27` … `ibug_67`); the jaw and brow contours (0–26) are
    /// drawn differently by different conventions (10–20 % of the eye distance apart on one
    /// face), so giving them would bend the template. Empty: every shared landmark.
    pub given_landmarks: Vec<String>,
}

impl Default for TransferParams {
    fn default() -> Self {
        TransferParams {
            full_weight_distance: 0.01,
            zero_weight_distance: 0.05,
            min_shared_landmarks: 4,
            given_landmarks: (27..68).map(|i| format!("ibug_{i}")).collect(),
        }
    }
}

/// What a transfer did.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct TransferReport {
    /// The source is the template itself (same vertices and triangles): its modes were taken as
    /// they are.
    pub identity: bool,
    /// Landmarks the source shares with the template by name (given to the template's fit).
    pub shared_landmarks: usize,
    /// Median and 90th percentile distance of the source's vertices to the fitted template,
    /// relative to the source's diagonal.
    pub distance_median: f64,
    /// See `distance_median`.
    pub distance_p90: f64,
    /// Source vertices that take the full modes / some / none.
    pub vertices_full: usize,
    /// See `vertices_full`.
    pub vertices_partial: usize,
    /// See `vertices_full`.
    pub vertices_none: usize,
    /// Surface error of the template's fit on the source (relative to the source's diagonal),
    /// median.
    pub fit_surface_error_median: f64,
    /// Wall time of the transfer (s).
    pub seconds: f64,
}

/// Where a transfer came from.
#[derive(Debug, Clone, Serialize)]
pub struct PriorOrigin {
    /// The prior's name.
    pub prior: String,
    /// Number of modes.
    pub modes: usize,
    /// The transfer's own report (as computed when it was made, for a cached one).
    pub transfer: TransferReport,
    /// Read from the cache (true) or computed by this run.
    pub cached: bool,
    /// The cache file, if one was read or written.
    pub cache_file: Option<String>,
    /// Why the cache was not used or not written, if so.
    pub cache_note: Option<String>,
}

impl FacePrior {
    /// Is `source` the template itself (same vertex count, same triangles)?
    pub fn is_template(&self, source: &Mesh) -> bool {
        source.positions.len() == self.template.positions.len() && source.triangles == self.template.triangles
    }

    /// The prior's modes on `source`'s vertices (module docs).
    pub fn transfer(&self, source: &Mesh, source_landmarks: &[SourceLandmark], params: &TransferParams) -> Result<(ShapeBasis, TransferReport)> {
        let t0 = std::time::Instant::now();
        if self.is_template(source) {
            let basis =
                ShapeBasis { names: self.basis.names.clone(), deltas: self.basis.deltas.iter().map(|d| d.iter().map(|&v| round_f32(v)).collect()).collect() };
            let report = TransferReport {
                identity: true,
                shared_landmarks: source_landmarks.len(),
                distance_median: 0.0,
                distance_p90: 0.0,
                vertices_full: source.positions.len(),
                vertices_partial: 0,
                vertices_none: 0,
                fit_surface_error_median: 0.0,
                seconds: t0.elapsed().as_secs_f64(),
            };
            return Ok((basis, report));
        }
        let shared = self.shared_landmarks(source, source_landmarks, &params.given_landmarks);
        let given = (shared.len() >= params.min_shared_landmarks).then_some(shared.as_slice());
        let input = RegisterInput {
            source: &self.template,
            source_landmarks: &self.landmarks,
            target: source,
            target_landmarks: given,
            names: InputNames {
                source: self.name.clone(),
                source_landmarks: format!("{} landmarks", self.name),
                target: "source face".into(),
                target_landmarks: None,
            },
        };
        let mut reg_params = RegisterParams::default();
        // The source is a clean mesh: nothing to clean away, and its pieces are all face.
        reg_params.clean.enabled = false;
        let reg = pipeline::register(&input, &reg_params, None)
            .map_err(|e| Error::numerical("face prior", format!("fitting the prior's template to the source failed: {e}")))?;
        let fitted = &reg.fitted;
        let bvh = Bvh::from_mesh(fitted);
        let similarity = reg.report.final_target_from_source;
        let linear = similarity.scale * similarity.rotation;
        let diag = source.bounds().diagonal();
        let (r0, r1) = (params.full_weight_distance * diag, params.zero_weight_distance.max(params.full_weight_distance) * diag);
        // Per source vertex: the closest point's triangle and barycentrics on the fitted template,
        // the mode weight there, and the distance (relative to the source diagonal).
        let hits: Vec<(u32, DVec3, f64, f64)> = source
            .positions
            .par_iter()
            .map(|&p| {
                bvh.closest_point(p, f64::INFINITY)
                    .map_or((0, DVec3::ZERO, 0.0, f64::INFINITY), |h| (h.triangle, h.barycentric, weight(h.distance, r0, r1), h.distance / diag))
            })
            .collect();
        let deltas = self
            .basis
            .deltas
            .par_iter()
            .map(|mode| {
                hits.iter()
                    .map(|&(t, b, w, _)| {
                        let [i, j, k] = fitted.triangles[t as usize];
                        let d = b.x * mode[i as usize] + b.y * mode[j as usize] + b.z * mode[k as usize];
                        round_f32(w * (linear * d))
                    })
                    .collect()
            })
            .collect();
        let mut dist: Vec<f64> = hits.iter().map(|h| h.3).collect();
        dist.sort_by(f64::total_cmp);
        let q = |f: f64| dist.get(((dist.len() as f64 - 1.0) * f).round() as usize).copied().unwrap_or(0.0);
        let report = TransferReport {
            identity: false,
            shared_landmarks: shared.len(),
            distance_median: q(0.5),
            distance_p90: q(0.9),
            vertices_full: hits.iter().filter(|h| h.2 >= 1.0).count(),
            vertices_partial: hits.iter().filter(|h| h.2 > 0.0 && h.2 < 1.0).count(),
            vertices_none: hits.iter().filter(|h| h.2 <= 0.0).count(),
            fit_surface_error_median: reg.report.surface_error.median,
            seconds: t0.elapsed().as_secs_f64(),
        };
        Ok((ShapeBasis { names: self.basis.names.clone(), deltas }, report))
    }

    /// The source's landmarks that the template also has (by name, among `given` unless it is
    /// empty), as target landmarks for the template's fit: the source vertex positions.
    fn shared_landmarks(&self, source: &Mesh, source_landmarks: &[SourceLandmark], given: &[String]) -> Vec<TargetLandmark> {
        source_landmarks
            .iter()
            .filter(|l| self.landmarks.iter().any(|t| t.name == l.name))
            .filter(|l| given.is_empty() || given.contains(&l.name))
            .filter_map(|l| {
                source.positions.get(l.vertex as usize).map(|p| TargetLandmark {
                    name: l.name.clone(),
                    position: p.to_array(),
                    triangle: None,
                    barycentric: None,
                })
            })
            .collect()
    }
}

/// The transfer weight at distance `d` (module docs).
fn weight(d: f64, r0: f64, r1: f64) -> f64 {
    if d <= r0 {
        1.0
    } else if d >= r1 {
        0.0
    } else {
        0.5 * (1.0 + (std::f64::consts::PI * (d - r0) / (r1 - r0)).cos())
    }
}

fn round_f32(v: DVec3) -> DVec3 {
    v.as_vec3().as_dvec3()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_weight_falls_smoothly_from_one_to_zero() {
        assert_eq!(weight(0.0, 1.0, 3.0), 1.0);
        assert_eq!(weight(1.0, 1.0, 3.0), 1.0);
        assert!((weight(2.0, 1.0, 3.0) - 0.5).abs() < 1e-12);
        assert_eq!(weight(3.0, 1.0, 3.0), 0.0);
        let mut prev = 1.0;
        for i in 0..=100 {
            let w = weight(1.0 + 2.0 * i as f64 / 100.0, 1.0, 3.0);
            assert!(w <= prev + 1e-15 && (0.0..=1.0).contains(&w));
            prev = w;
        }
    }
}

//! The registration's per-vertex quality (`quality.json` beside its outputs, written by
//! `fr register`): provenance and confidence, their colours, and the gap between the fitted
//! layer and the scan that the renderer's depth bias must cover.
//!
//! Colours: confidence through red (0) → yellow → green (1), the ramp of the GLB's `COLOR_0`
//! ([`fr_core::quality::confidence_color`]); provenance fitted blue, filled orange, rejected red.

use fr_core::Mesh;
use fr_core::bvh::Bvh;
use fr_core::quality::Provenance;
use glam::DVec3;

/// Per-vertex quality of the loaded registration (`quality.json` read back, or a re-run's).
pub type VertexQuality = fr_core::io::output::QualityFile;

/// The in-memory quality of a registration (a refinement re-run) as the folder's file holds it.
pub fn of_registration(q: &fr_core::quality::Quality) -> VertexQuality {
    VertexQuality {
        provenance: q.vertices.provenance.clone(),
        confidence: q.vertices.confidence.clone(),
        summary: serde_json::to_value(&q.summary).unwrap_or(serde_json::Value::Null),
    }
}

/// Colour of a confidence (linear RGB): the ramp of the GLB's `COLOR_0`.
pub use fr_core::quality::confidence_color;

/// Colour of a provenance (linear RGB).
pub fn provenance_color(p: Provenance) -> [f32; 3] {
    match p {
        Provenance::Fitted => [0.10, 0.35, 0.85],
        Provenance::Filled => [0.95, 0.55, 0.05],
        Provenance::Rejected => [0.80, 0.05, 0.05],
    }
}

/// Label of a provenance in the legend.
pub fn provenance_label(p: Provenance) -> &'static str {
    match p {
        Provenance::Fitted => "fitted (on scan data)",
        Provenance::Filled => "filled (no scan data)",
        Provenance::Rejected => "rejected (scan data refused)",
    }
}

/// Scan vertices farther than this from the fitted surface (relative to the target diagonal)
/// are not where the two layers coincide and do not count in [`layer_gap`].
pub const GAP_GATE: f64 = 0.02;

/// Most scan vertices [`layer_gap`] measures (an even stride over larger scans).
pub const GAP_SAMPLES: usize = 50_000;

/// [`layer_gap`] in medians of the distances: the scan's noise about a smooth fit is spread
/// about evenly on both sides, and [`GAP_MEDIANS`] medians of |noise| reach over its bulk (for
/// Gaussian noise the median of |n| is 0.67 σ: 2.5 medians ≈ 1.7 σ, and the renderer's 1.5× of
/// it ≈ 2.5 σ, the 99th percentile of |n|). A median, not a high percentile: where the fit
/// really lies behind the scan over part of the face (a misfit), the scan must still show.
pub const GAP_MEDIANS: f64 = 2.5;

/// How far the scan pokes out of the fitted surface where the two coincide, from its noise:
/// [`GAP_MEDIANS`] × the median distance from the scan's vertices (those a triangle uses) within
/// [`GAP_GATE`] × D of the fitted mesh to it (target units; 0 when none is that close). The
/// renderer pulls the fitted layer towards the eye by a multiple of it, so scan noise and the
/// fit's chords do not speckle through it.
pub fn layer_gap(fitted: &Mesh, positions: &[DVec3], target: &Mesh) -> f64 {
    let bvh = Bvh::new(positions, &fitted.triangles);
    let d = target.bounds().diagonal();
    let step = target.positions.len().div_ceil(GAP_SAMPLES).max(1);
    let mut used = vec![false; target.positions.len()];
    for &v in target.triangles.iter().flatten() {
        used[v as usize] = true;
    }
    let probes: Vec<DVec3> = target.positions.iter().zip(&used).filter(|&(_, &u)| u).map(|(&p, _)| p).step_by(step).collect();
    let near: Vec<f64> = bvh.closest_points(&probes, GAP_GATE * d).into_iter().flatten().map(|h| h.distance).collect();
    if near.is_empty() { 0.0 } else { GAP_MEDIANS * crate::heatmap::quantile(&near, 0.5) }
}

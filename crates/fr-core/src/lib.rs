//! # fr-core
//!
//! Fits a clean, animated source face model onto a scanned target face.
//! The method, stage by stage (one module each):
//!
//! | module | stage |
//! | --- | --- |
//! | [`mesh`] | the triangle mesh with its own UV indices |
//! | [`io`] | OBJ/MTL, glTF/GLB, PLY, landmark JSON, atomic writes (the only module doing file I/O) |
//! | [`clean`] | cleaning a scan: duplicate vertices, degenerate triangles, noise pieces, orientation |
//! | [`topology`] | mesh adjacency: edges with their triangles, half-edges, border, neighbours |
//! | [`batch`] | parallel batches of queries in Morton order, results by query index |
//! | [`spatial`] | k-d tree over points (kiddo) |
//! | [`bvh`] | BVH over triangles: closest points and ray casts |
//! | [`rigid`] | SVD rigid / similarity fit (Kabsch, Umeyama) |
//! | [`correspondence`] | gated closest-point pairs on a target surface (basis fit, refinement) |
//! | [`icp`] | point-to-point ICP with PCL's stopping criteria |
//! | [`align`] | initial alignment, from landmarks or fully automatic |
//! | [`landmarks`] | landmark sets and the regional-ICP landmark search |
//! | [`basis`] | fitting the source's linear shape basis (identity modes, blendshapes) to the target |
//! | [`prior`] | the face prior: a template's modes carried onto any source topology |
//! | [`tps`] | thin-plate spline φ(r) = r: fit by dense LU, warp, Jacobian |
//! | [`refine`] | dense non-rigid refinement after the landmark TPS |
//! | [`texture`] | texture transfer: per-vertex UV transfer and texture map synthesis |
//! | [`metrics`] | fitting error statistics |
//! | [`quality`] | per-vertex provenance (fitted / filled / rejected) and confidence of a fit, and its headline |
//! | [`mvc`] | mean value coordinates of region interiors w.r.t. their boundary loops |
//! | [`animation`] | regions, marker training, markers → boundary → interior, retargeting |
//! | [`pipeline`] | the stages composed, with documented parameters |
//! | [`track`] | expression scans tracked from the fitted neutral: a person's own blendshapes |
//!
//! The layers these modules form and which way their imports run are in the repository's
//! `ARCHITECTURE.md` (checked by `tests/layers.rs` of this crate).
//!
//! # Conventions
//!
//! Lengths in parameter structs and reports are relative unless their name ends in `_abs`, and
//! each field's doc says relative to what. Which reference a length uses follows what it
//! measures:
//!
//! | reference | fields |
//! | --- | --- |
//! | the **target's** bounding-box diagonal D (distances on the scan) | every length of [`icp::IcpParams`] (also as the pipeline's ICP and the landmark regions' ICP), the fine alignment gate ([`align::AlignParams`]), the refinement gates ([`refine::RefineParams`]), the basis fit's gate ([`basis::BasisParams`]), the face-area gate, the texture casts ([`texture::CastParams`]), every reported surface error and residual |
//! | the **source's** diagonal (lengths on the face model) | TPS λ (the pipeline's landmark TPS, the refinement stages, the retargeting deformation in [`animation`]), the landmark search's region radii ([`landmarks::LandmarkSearchParams`]: the aligned source's), the alignment score's inlier gate (the scaled source's) |
//! | the mesh's own diagonal | [`clean::CleanParams::merge_distance`] |
//! | a ratio | the alignment's scale hypotheses (multiples of target / source diagonal); the marker ridge λ (of the mean squared marker displacement) |
//!
//! Angles are in radians; transforms are named `target_from_source`.

// `!(x > 0.0)` and friends are deliberate throughout: they are also true for NaN, which must be
// rejected (`x <= 0.0` would let NaN through).
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod align;
pub mod animation;
pub mod basis;
pub mod batch;
pub mod bvh;
pub mod clean;
pub mod correspondence;
mod cpu;
pub mod error;
pub mod icp;
pub mod io;
pub mod job;
pub mod landmarks;
pub mod lu;
pub mod mesh;
pub mod metrics;
pub mod mvc;
pub mod pipeline;
pub mod prior;
pub mod quality;
pub mod refine;
pub mod rigid;
pub mod spatial;
#[cfg(test)]
mod testing;
pub mod texture;
pub mod topology;
pub mod tps;
pub mod track;

pub use error::{Error, Result};
pub use mesh::{Aabb, Mesh, TextureRef, UvChannel};

/// Reports progress of long work: `(stage, done, total)`, from one thread at a time.
/// [`pipeline::register`] calls it once as each stage starts (`done = 0, total = 1`) and once as
/// it ends (`1, 1`), stage names as in the report's timings; within the `refine` stage the
/// refinement reports `("refine", k, n)` as each of its `n` stages ends ([`refine::refine`]).
pub type Progress<'a> = &'a (dyn Fn(&str, u64, u64) + Sync);

/// fr-core's version, written into reports.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

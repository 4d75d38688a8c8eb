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
//! | [`mvc`] | mean value coordinates of region interiors w.r.t. their boundary loops |
//! | [`animation`] | regions, marker training, markers → boundary → interior, retargeting |
//! | [`pipeline`] | the stages composed, with documented parameters |
//! | [`track`] | expression scans tracked from the fitted neutral: a person's own blendshapes |
//!
//! Conventions: lengths in parameter structs are relative to the target's bounding-box diagonal
//! unless their name ends in `_abs`; angles are in radians; transforms are named
//! `target_from_source`.

pub mod align;
pub mod animation;
pub mod basis;
pub mod bvh;
pub mod clean;
pub mod correspondence;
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
pub mod refine;
pub mod rigid;
pub mod spatial;
#[cfg(test)]
mod testing;
pub mod texture;
pub mod tps;
pub mod track;

pub use error::{Error, Result};
pub use mesh::{Aabb, Mesh, TextureRef, UvChannel};

/// Reports progress of long work: `(stage, done, total)`. Stages call it from one thread at a time.
pub type Progress<'a> = &'a (dyn Fn(&str, u64, u64) + Sync);

/// fr-core's version, written into reports.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

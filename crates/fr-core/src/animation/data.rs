//! The animation stage's data: region sets, marker sets, marker trajectories and morph-target
//! animations, with the checks that need no mesh (region and marker sets) or only its vertex
//! count (markers). [`crate::io`] reads and writes them; [`super::RegionSet`] checks a region
//! set against the mesh.

use std::collections::HashSet;

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::{Error, Mesh, Result};

/// One region as written in a region file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionSpec {
    /// Region name (unique in the file).
    pub name: String,
    /// Ordered boundary loop: consecutive vertices (and the last and the first) share a mesh edge.
    pub boundary: Vec<u32>,
    /// Interior vertices; `None`: every vertex the loop encloses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interior: Option<Vec<u32>>,
}

/// A region file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionFile {
    /// Free-form description (how the set was made).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// The regions.
    pub regions: Vec<RegionSpec>,
}

/// A marker: a named vertex of the source face.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Marker {
    /// Name (unique), as used in trajectory CSV files.
    pub name: String,
    /// Vertex id (0-based) on the rest mesh.
    pub vertex: u32,
}

/// Marker trajectories read from CSV.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MarkerTrajectories {
    /// Frame numbers as in the file (contiguous, increasing).
    pub frames: Vec<i64>,
    /// Marker names, in order of first appearance.
    pub markers: Vec<String>,
    /// `positions[frame][marker]`.
    pub positions: Vec<Vec<DVec3>>,
}

/// A morph-target animation: weights over time.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MorphAnimation {
    /// Animation name (`animation_<i>` when the file gives none).
    pub name: String,
    /// Key times in seconds, strictly increasing.
    pub times: Vec<f64>,
    /// Weights per key time, one per morph target: `weights[frame][target]`.
    pub weights: Vec<Vec<f64>>,
}

/// File-level checks of a region set (no mesh needed).
pub fn check_region_file(file: &RegionFile, what: &str) -> Result<()> {
    let err = |m: String| Error::InvalidRegions { what: what.to_string(), message: m };
    if file.regions.is_empty() {
        return Err(err("the file has no regions".into()));
    }
    let mut names = HashSet::new();
    for (i, r) in file.regions.iter().enumerate() {
        if r.name.trim().is_empty() {
            return Err(err(format!("regions[{i}] has an empty name")));
        }
        if !names.insert(r.name.as_str()) {
            return Err(err(format!("two regions are named {:?}", r.name)));
        }
        if r.boundary.len() < 3 {
            return Err(err(format!("region {:?}: the boundary loop has {} vertices, at least 3 are needed", r.name, r.boundary.len())));
        }
    }
    Ok(())
}

/// File-level checks of a marker set (no mesh needed): not empty, no two markers with the same
/// name or on the same vertex. `what` names the set in errors.
pub fn check_marker_list(markers: &[Marker], what: &str) -> Result<()> {
    if markers.is_empty() {
        return Err(Error::input(what, "the marker list is empty"));
    }
    let mut names = HashSet::new();
    let mut verts = HashSet::new();
    for m in markers {
        if !names.insert(m.name.as_str()) {
            return Err(Error::input(what, format!("two markers are named {:?}", m.name)));
        }
        if !verts.insert(m.vertex) {
            return Err(Error::input(what, format!("two markers sit on vertex {}", m.vertex)));
        }
    }
    Ok(())
}

/// Markers must name vertices of `mesh` ("markers outside the mesh" otherwise).
pub fn check_markers(markers: &[Marker], mesh: &Mesh, what: &str) -> Result<()> {
    let n = mesh.positions.len();
    if let Some(m) = markers.iter().find(|m| m.vertex as usize >= n) {
        return Err(Error::input(what, format!("marker {:?} is on vertex {}, outside the mesh ({n} vertices)", m.name, m.vertex)));
    }
    Ok(())
}

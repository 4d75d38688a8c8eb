//! Landmark sets and the regional-ICP landmark search.

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// A named landmark on the source mesh: a vertex id (0-based).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceLandmark {
    /// Landmark name, e.g. `"ibug_30"` or `"nose_tip"`.
    pub name: String,
    /// Vertex index into the source mesh.
    pub vertex: u32,
}

/// A named landmark position on the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetLandmark {
    /// Landmark name (matches a source landmark's name).
    pub name: String,
    /// Position in target coordinates.
    pub position: [f64; 3],
    /// Target triangle the position lies on, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub triangle: Option<u32>,
    /// Barycentric coordinates in that triangle, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub barycentric: Option<[f64; 3]>,
}

impl TargetLandmark {
    /// Position as a vector.
    pub fn point(&self) -> DVec3 {
        DVec3::from_array(self.position)
    }
}
